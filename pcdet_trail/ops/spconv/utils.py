"""spconv.pytorch.utils's location for `PointToVoxel` (the implementation lives in pcdet_trail.ops.voxel)."""
from ..voxel import PointToVoxel

__all__ = ["PointToVoxel"]
