"""Registry of MODEL.VFE classes, keyed by the cfg `NAME` (OpenPCDet's `__all__` dict)."""
from pcdet_trail.utils.registry import make_register
from .dynamic_mean_vfe import DynamicMeanVFE
from .mean_vfe import MeanVFE
from .vfe_template import VFETemplate

__all__ = {
    'VFETemplate': VFETemplate,
    'MeanVFE': MeanVFE,
    'DynMeanVFE': DynamicMeanVFE,
}

register = make_register(__all__, "MODEL.VFE")
