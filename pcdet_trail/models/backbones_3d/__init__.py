"""Registry of 3D backbones, keyed by the cfg `NAME` (OpenPCDet's `__all__` dict)."""
from pcdet_trail.utils.registry import make_register
from .spconv_backbone import VoxelBackBone8x, VoxelResBackBone8x

__all__ = {
    'VoxelBackBone8x': VoxelBackBone8x,
    'VoxelResBackBone8x': VoxelResBackBone8x,
}

register = make_register(__all__, "MODEL.BACKBONE_3D")
