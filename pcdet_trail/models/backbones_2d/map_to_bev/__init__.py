"""Registry of MODEL.MAP_TO_BEV classes, keyed by the cfg `NAME` (OpenPCDet's `__all__` dict)."""
from pcdet_trail.utils.registry import make_register
from .height_compression import HeightCompression

__all__ = {
    'HeightCompression': HeightCompression,
}

register = make_register(__all__, "MODEL.MAP_TO_BEV")
