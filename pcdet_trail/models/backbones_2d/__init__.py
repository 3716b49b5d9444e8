"""Registry of 2D (BEV) backbones, keyed by the cfg `NAME` (OpenPCDet's `__all__` dict)."""
from pcdet_trail.utils.registry import make_register
from .base_bev_backbone import BaseBEVBackbone

__all__ = {
    'BaseBEVBackbone': BaseBEVBackbone,
}

register = make_register(__all__, "MODEL.BACKBONE_2D")
