"""Registry of 3D backbones, keyed by the cfg `NAME` (OpenPCDet's `__all__` dict)."""
from pcdet_trail.utils.registry import make_register

__all__ = {}

register = make_register(__all__, "MODEL.BACKBONE_3D")
