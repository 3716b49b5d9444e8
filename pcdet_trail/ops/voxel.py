"""Hard voxelization with spconv 2.x's `PointToVoxel` semantics (spconv.pytorch.utils.PointToVoxel).

Semantics (those of spconv's CPU `point_to_voxel_static`, output identical, order included):
* a point's cell is `floor((p - min) / vsize)` per axis in the point's dtype; points whose cell is outside
  `[0, grid_size)` are dropped; grid_size = round((max - min) / vsize), half away from zero;
* voxels are numbered in order of the first point that falls in them; once `max_num_voxels` exist,
  points of new cells are dropped;
* a voxel keeps its first `max_num_points_per_voxel` points in input order; later ones are dropped;
* indices are `[z, y, x]` int32.

The CPU runs a serial numba loop (spconv's algorithm, with a hash table in place of its dense grid);
other devices, and the CPU when numba is missing (`ops._numba`), run an equivalent sort-based torch path.
"""
from __future__ import annotations

from typing import List, Sequence, Tuple

import numpy as np
import torch

from ._numba import njit, use_kernels

_EMPTY = np.int64(-1)
_FIB = np.uint64(11400714819323198485)  # Fibonacci hashing multiplier


def _round_half_away(x: np.float32) -> int:
    """std::round on a float: halves go away from zero (np.round would go to even)."""
    return int(np.sign(x) * np.floor(np.abs(x) + np.float32(0.5)))


@njit(cache=True)
def _voxelize_kernel(points, vsize, lower, grid, max_voxels, max_points):
    """points (N, C); vsize/lower (3,) zyx in the points' dtype; grid (3,) zyx int64."""
    n, num_features = points.shape
    cap = max(1, min(n, max_voxels))
    bits = 4
    while (1 << bits) < 2 * cap:
        bits += 1
    mask = (1 << bits) - 1
    shift = np.uint64(64 - bits)
    table_keys = np.full(1 << bits, _EMPTY, dtype=np.int64)
    table_vals = np.empty(1 << bits, dtype=np.int64)
    voxels = np.zeros((cap, max_points, num_features), dtype=np.float32)
    coords = np.empty((cap, 3), dtype=np.int32)
    counts = np.zeros(cap, dtype=np.int32)
    point_voxel = np.full(n, -1, dtype=np.int64)
    num_voxels = 0
    cell = np.empty(3, dtype=np.int64)
    for i in range(n):
        inside = True
        for j in range(3):
            f = (points[i, 2 - j] - lower[j]) / vsize[j]
            if not (f >= 0 and f < grid[j]):
                inside = False
                break
            cell[j] = np.int64(f)
        if not inside:
            continue
        key = (cell[0] * grid[1] + cell[1]) * grid[2] + cell[2]
        slot = np.int64((np.uint64(key) * _FIB) >> shift)
        while table_keys[slot] != key and table_keys[slot] != _EMPTY:
            slot = (slot + 1) & mask
        if table_keys[slot] == _EMPTY:
            if num_voxels >= max_voxels:
                continue
            table_keys[slot] = key
            table_vals[slot] = num_voxels
            coords[num_voxels, 0] = cell[0]
            coords[num_voxels, 1] = cell[1]
            coords[num_voxels, 2] = cell[2]
            num_voxels += 1
        v = table_vals[slot]
        point_voxel[i] = v
        c = counts[v]
        if c < max_points:
            for k in range(num_features):
                voxels[v, c, k] = points[i, k]
            counts[v] = c + 1
    return voxels[:num_voxels], coords[:num_voxels], counts[:num_voxels], point_voxel


def _voxelize_torch(points: torch.Tensor, vsize: torch.Tensor, lower: torch.Tensor, grid: Sequence[int],
                    max_voxels: int, max_points: int) -> Tuple[torch.Tensor, ...]:
    """Sort-based equivalent of the serial loop (for CUDA; same output, order included)."""
    device = points.device
    n = points.shape[0]
    grid_t = torch.tensor(list(grid), device=device)
    cell_f = (points[:, [2, 1, 0]] - lower) / vsize  # (N, 3) zyx
    inside = ((cell_f >= 0) & (cell_f < grid_t)).all(dim=1)  # (N,)
    cell = torch.where(inside[:, None], cell_f, torch.zeros_like(cell_f)).long()
    keys = (cell[:, 0] * grid[1] + cell[:, 1]) * grid[2] + cell[:, 2]
    keys = torch.where(inside, keys, torch.full_like(keys, int(np.prod(grid))))  # outside: one last group
    sorted_keys, order = torch.sort(keys, stable=True)  # points of a cell stay in input order
    is_start = torch.ones(n, dtype=torch.bool, device=device)
    is_start[1:] = sorted_keys[1:] != sorted_keys[:-1]
    group = torch.cumsum(is_start, 0) - 1  # (N,) cell id per sorted point
    starts = is_start.nonzero().squeeze(1)  # (G,)
    rank = torch.arange(n, device=device) - starts[group]  # position of the point inside its cell
    group_inside = inside[order[starts]]
    first_point = torch.where(group_inside, order[starts], torch.full_like(starts, n))
    voxel_order = torch.argsort(first_point)[: max_voxels]  # cells by first point, capped
    voxel_order = voxel_order[group_inside[voxel_order]]
    num_voxels = voxel_order.shape[0]
    group_to_voxel = torch.full_like(starts, -1)
    group_to_voxel[voxel_order] = torch.arange(num_voxels, device=device)
    voxel_of_sorted = group_to_voxel[group]  # (N,)
    point_voxel = torch.empty_like(voxel_of_sorted)
    point_voxel[order] = voxel_of_sorted
    keep = (voxel_of_sorted >= 0) & (rank < max_points)
    voxels = torch.zeros(num_voxels, max_points, points.shape[1], dtype=torch.float32, device=device)
    voxels[voxel_of_sorted[keep], rank[keep]] = points[order[keep]].float()
    counts = torch.bincount(voxel_of_sorted[keep], minlength=num_voxels).int()
    coords = cell[order[starts[voxel_order]]].int()
    return voxels, coords, counts, point_voxel


def _fill_empty_with_mean(voxels: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """Empty slots of each voxel take the mean of its points (spconv's empty_mean)."""
    max_points = voxels.shape[1]
    filled = torch.arange(max_points, device=voxels.device)[None, :] < counts[:, None]  # (V, P)
    mean = voxels.sum(dim=1) / counts.clamp(min=1)[:, None].float()  # (V, C)
    return torch.where(filled[:, :, None], voxels, mean[:, None, :])


class PointToVoxel:
    """Point cloud (N, C) -> voxels (V, max_pts, C), indices (V, 3) int32 [z, y, x], num points (V,) int32.

    Attributes `vsize`, `grid_size`, `coors_range` are in z, y, x order, as spconv's. Outputs are on the
    device of the input points (the `device` argument is kept for spconv compatibility).
    """

    def __init__(self, vsize_xyz: Sequence[float], coors_range_xyz: Sequence[float], num_point_features: int,
                 max_num_voxels: int, max_num_points_per_voxel: int, device: torch.device = torch.device("cpu")):
        vsize = np.asarray(vsize_xyz, dtype=np.float32).reshape(-1)
        coors_range = np.asarray(coors_range_xyz, dtype=np.float32).reshape(-1)
        if vsize.shape != (3,) or coors_range.shape != (6,):
            raise ValueError(f"PointToVoxel: vsize_xyz needs 3 values and coors_range_xyz 6, got "
                             f"{list(vsize_xyz)} and {list(coors_range_xyz)}")
        if (vsize <= 0).any() or (coors_range[3:] <= coors_range[:3]).any():
            raise ValueError(f"PointToVoxel: need vsize_xyz > 0 and coors_range_xyz max > min, got "
                             f"{list(vsize_xyz)} and {list(coors_range_xyz)}")
        for name, value in (("num_point_features", num_point_features), ("max_num_voxels", max_num_voxels),
                            ("max_num_points_per_voxel", max_num_points_per_voxel)):
            if int(value) != value or value <= 0:
                raise ValueError(f"PointToVoxel: {name} must be a positive int, got {value!r}")
        self.ndim = 3
        self.device = torch.device(device)
        self.num_point_features = int(num_point_features)
        self.max_num_voxels = int(max_num_voxels)
        self.max_num_points_per_voxel = int(max_num_points_per_voxel)
        self.vsize: List[float] = [float(v) for v in vsize[::-1]]  # zyx
        lower, upper = coors_range[:3][::-1], coors_range[3:][::-1]
        self.coors_range: List[float] = [float(v) for v in np.concatenate([lower, upper])]
        self.grid_size: List[int] = [_round_half_away((u - l) / v) for u, l, v in zip(upper, lower, vsize[::-1])]
        if min(self.grid_size) <= 0:
            raise ValueError(f"PointToVoxel: the grid {self.grid_size} (z, y, x) is empty for vsize {list(vsize_xyz)}")
        self.grid_stride: List[int] = [self.grid_size[1] * self.grid_size[2], self.grid_size[2], 1]

    def __call__(self, pc: torch.Tensor, clear_voxels: bool = True,
                 empty_mean: bool = False) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        voxels, indices, num_points, _ = self.generate_voxel_with_id(pc, clear_voxels, empty_mean)
        return voxels, indices, num_points

    def generate_voxel_with_id(self, pc: torch.Tensor, clear_voxels: bool = True,
                               empty_mean: bool = False
                               ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Also returns pc_voxel_id (N,) int64: each point's voxel (kept or not, if the voxel exists), else -1."""
        self._check_points(pc)
        with torch.no_grad():
            vsize = torch.tensor(self.vsize, dtype=torch.float32).to(pc.dtype)
            lower = torch.tensor(self.coors_range[:3], dtype=torch.float32).to(pc.dtype)
            if use_kernels(pc.device):
                outputs = _voxelize_kernel(pc.contiguous().numpy(), vsize.numpy(), lower.numpy(),
                                           np.array(self.grid_size, dtype=np.int64), self.max_num_voxels,
                                           self.max_num_points_per_voxel)
                voxels, indices, num_points, point_voxel = (torch.from_numpy(a) for a in outputs)
            else:
                voxels, indices, num_points, point_voxel = _voxelize_torch(
                    pc, vsize.to(pc.device), lower.to(pc.device), self.grid_size, self.max_num_voxels,
                    self.max_num_points_per_voxel)
            if empty_mean:
                voxels = _fill_empty_with_mean(voxels, num_points)
        return voxels, indices, num_points, point_voxel

    def _check_points(self, pc: torch.Tensor) -> None:
        if not isinstance(pc, torch.Tensor):
            raise ValueError(f"PointToVoxel: pc must be a torch.Tensor (N, {self.num_point_features}), got "
                             f"{type(pc).__name__}")
        if pc.dim() != 2 or pc.shape[1] != self.num_point_features:
            raise ValueError(f"PointToVoxel: pc must have shape (N, {self.num_point_features}), got {tuple(pc.shape)}")
        if pc.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"PointToVoxel: pc must be float32 or float64, got {pc.dtype}")
        xyz = pc[:, :3]
        has_nan = np.isnan(xyz.numpy()).any() if pc.device.type == "cpu" else bool(torch.isnan(xyz).any())
        if has_nan:
            raise ValueError("PointToVoxel: pc has NaN coordinates (columns x, y, z)")
