"""Registry of MODEL.PFE classes, keyed by the cfg `NAME` (OpenPCDet's `__all__` dict)."""
from pcdet_trail.utils.registry import make_register

from .voxel_set_abstraction import VoxelSetAbstraction

__all__ = {
    'VoxelSetAbstraction': VoxelSetAbstraction,
}

register = make_register(__all__, "MODEL.PFE")
