"""Dynamic voxelization by scatter-mean: every point of the range goes to its voxel and a voxel's feature is
the mean of all its points (no cap on points or voxels), the op behind OpenPCDet's `DynamicMeanVFE`
(`pcdet/models/backbones_3d/vfe/dynamic_mean_vfe.py`, which uses torch_scatter; this is pure torch).

* a point's cell is `floor((xyz - range_min) / voxel_size)` in float32 per axis; points whose cell is outside
  `[0, grid_size)` are dropped;
* voxels are listed in ascending order of the key `((b * X + x) * Y + y) * Z + z` (OpenPCDet's `torch.unique`
  of its merged coordinates), coordinates returned as `[b, z, y, x]` int32;
* the sums are accumulated in float64 and divided by the count before rounding to the input dtype: the sum of
  a voxel's float32 points is then exact (in practice) whatever order the device adds them in, so CPU and
  CUDA give the same bits.
"""
from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np
import torch


def point_voxel_cells(xyz: torch.Tensor, point_cloud_range: Sequence[float], voxel_size: Sequence[float],
                      grid_size: Sequence[int]) -> Tuple[torch.Tensor, torch.Tensor]:
    """xyz (N, 3) -> (cells (N, 3) long [x, y, z], inside (N,) bool: the cell is in the grid)."""
    lower = torch.as_tensor(np.asarray(point_cloud_range, dtype=np.float32)[0:3], device=xyz.device)
    size = torch.as_tensor(np.asarray(voxel_size, dtype=np.float32), device=xyz.device)
    grid = torch.as_tensor(np.asarray(grid_size, dtype=np.int64), device=xyz.device)
    cells = torch.floor((xyz.float() - lower) / size)  # (N, 3) float32, as OpenPCDet
    inside = ((cells >= 0) & (cells < grid)).all(dim=1)
    return torch.where(inside[:, None], cells, 0).long(), inside


def dynamic_voxel_mean(points: torch.Tensor, point_cloud_range: Sequence[float], voxel_size: Sequence[float],
                       grid_size: Sequence[int]) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """points (N, 1 + C) [b, x, y, z, ...] -> voxel_features (V, C) mean of the points' C columns,
    voxel_coords (V, 4) int32 [b, z, y, x], voxel_num_points (V,) int32 (see the module docstring)."""
    if points.dim() != 2 or points.shape[1] < 4:
        raise ValueError(f"dynamic voxelization: points must be (N, 1 + C >= 4) [b, x, y, z, ...], "
                         f"got {tuple(points.shape)}")
    size_x, size_y, size_z = (int(g) for g in grid_size)
    cells, inside = point_voxel_cells(points[:, 1:4], point_cloud_range, voxel_size, grid_size)
    points, cells = points[inside], cells[inside]
    batch_idx = points[:, 0].long()
    key = ((batch_idx * size_x + cells[:, 0]) * size_y + cells[:, 1]) * size_z + cells[:, 2]  # (N,)
    unique_keys, inverse, counts = torch.unique(key, sorted=True, return_inverse=True, return_counts=True)
    data = points[:, 1:]
    sums = torch.zeros((unique_keys.shape[0], data.shape[1]), dtype=torch.float64, device=points.device)
    sums.index_add_(0, inverse, data.double())
    features = (sums / counts[:, None].double()).to(data.dtype)  # (V, C)
    z = unique_keys % size_z
    y = (unique_keys // size_z) % size_y
    x = (unique_keys // (size_z * size_y)) % size_x
    b = unique_keys // (size_z * size_y * size_x)
    coords = torch.stack([b, z, y, x], dim=1).int()  # (V, 4) [b, z, y, x]
    return features, coords, counts.int()
