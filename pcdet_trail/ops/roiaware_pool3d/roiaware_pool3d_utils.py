"""Points-in-boxes tests and RoI-aware 3D pooling, OpenPCDet's `roiaware_pool3d_utils` API in pure torch.

The inside test is OpenPCDet's, in float32: a point is in a box when |z - cz| <= dz / 2 and, in the
box frame, |local x| < dx / 2 + margin and |local y| < dy / 2 + margin; the margin is 1e-2 in
`points_in_boxes_cpu` (OpenPCDet's CPU kernel) and 1e-5 everywhere else (its CUDA kernels).
"""
from __future__ import annotations

from typing import Tuple, Union

import numpy as np
import torch
import torch.nn as nn
from torch.autograd import Function

ArrayLike = Union[np.ndarray, torch.Tensor]
CPU_MARGIN = 1e-2
GPU_MARGIN = 1e-5
_CHUNK_ELEMENTS = 1 << 22


def _check_last_dim(tensor: ArrayLike, ndim: int, last: int, name: str, layout: str) -> None:
    if not isinstance(tensor, (np.ndarray, torch.Tensor)) or tensor.ndim != ndim or tensor.shape[-1] != last:
        shape = tuple(tensor.shape) if isinstance(tensor, (np.ndarray, torch.Tensor)) else type(tensor).__name__
        raise ValueError(f"{name}: expected shape {layout}, got {shape}")


def box_local_coords(points: torch.Tensor, boxes: torch.Tensor, margin: float):
    """Inside mask and box-frame offsets of points (N, 3) for boxes (M, 7), all (M, N), float32 math.

    Returns (inside bool, local_x, local_y, local_z).
    """
    shift = points[None, :, :] - boxes[:, None, 0:3]  # (M, N, 3)
    cosa, sina = torch.cos(-boxes[:, 6:7]), torch.sin(-boxes[:, 6:7])  # (M, 1)
    local_x = shift[..., 0] * cosa + shift[..., 1] * (-sina)
    local_y = shift[..., 0] * sina + shift[..., 1] * cosa
    local_z = shift[..., 2]
    inside = ((local_z.abs() <= boxes[:, 5:6] / 2) & (local_x.abs() < boxes[:, 3:4] / 2 + margin)
              & (local_y.abs() < boxes[:, 4:5] / 2 + margin))
    return inside, local_x, local_y, local_z


def points_in_boxes_mask(points: torch.Tensor, boxes: torch.Tensor, margin: float = GPU_MARGIN) -> torch.Tensor:
    """(M, N) bool: point n inside box m; points (N, 3), boxes (M, 7+); chunked over boxes."""
    points, boxes = points[:, 0:3].float(), boxes[:, 0:7].float()
    out = torch.zeros((boxes.shape[0], points.shape[0]), dtype=torch.bool, device=points.device)
    step = max(1, _CHUNK_ELEMENTS // max(points.shape[0], 1))
    for start in range(0, boxes.shape[0], step):
        out[start:start + step] = box_local_coords(points, boxes[start:start + step], margin)[0]
    return out


def points_in_boxes_cpu(points: ArrayLike, boxes: ArrayLike) -> ArrayLike:
    """(M, N) int32 mask of points (N, 3) inside boxes (M, 7); numpy in -> numpy out (margin 1e-2)."""
    _check_last_dim(boxes, 2, 7, "boxes", "(M, 7) [x, y, z, dx, dy, dz, heading]")
    _check_last_dim(points, 2, 3, "points", "(N, 3)")
    is_numpy = isinstance(points, np.ndarray)
    pts = torch.from_numpy(np.asarray(points, dtype=np.float32)) if is_numpy else points
    bxs = torch.from_numpy(np.asarray(boxes, dtype=np.float32)) if isinstance(boxes, np.ndarray) else boxes
    mask = points_in_boxes_mask(pts, bxs.to(pts.device), margin=CPU_MARGIN).int()
    return mask.numpy() if is_numpy else mask


def points_in_boxes_gpu(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """(B, N) int32 index of the first box (B, M, 7) containing each point (B, N, 3), -1 for none.

    Runs on any device despite the name (kept for drop-in use).
    """
    _check_last_dim(points, 3, 3, "points", "(B, N, 3)")
    _check_last_dim(boxes, 3, 7, "boxes", "(B, M, 7) [x, y, z, dx, dy, dz, heading]")
    if points.shape[0] != boxes.shape[0]:
        raise ValueError(f"points has {points.shape[0]} frames but boxes has {boxes.shape[0]}")
    out = torch.full(points.shape[:2], -1, dtype=torch.int32, device=points.device)
    for b in range(points.shape[0]):  # loop over frames
        mask = points_in_boxes_mask(points[b], boxes[b], margin=GPU_MARGIN)  # (M, N)
        if mask.shape[0] > 0:
            out[b] = torch.where(mask.any(dim=0), mask.int().argmax(dim=0), -1).int()
    return out


def _voxel_assignment(rois: torch.Tensor, pts: torch.Tensor, out_size: Tuple[int, int, int],
                      max_pts_each_voxel: int) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Points kept per RoI voxel, in point order, at most max_pts_each_voxel - 1 each (OpenPCDet's cap).

    Returns (group (K,) flat roi*voxel index, point (K,) index, count (R * V,) kept points per voxel).
    """
    out_x, out_y, out_z = out_size
    num_voxels = out_x * out_y * out_z
    groups, points = [], []
    step = max(1, _CHUNK_ELEMENTS // max(pts.shape[0], 1))
    for start in range(0, rois.shape[0], step):
        chunk = rois[start:start + step]
        inside, local_x, local_y, local_z = box_local_coords(pts, chunk, GPU_MARGIN)
        r, p = torch.nonzero(inside, as_tuple=True)  # row-major: by roi, then point index
        dims = chunk[r, 3:6]  # (K, 3)
        cells = []
        for local, extent, size in ((local_x[r, p], dims[:, 0], out_x), (local_y[r, p], dims[:, 1], out_y),
                                    (local_z[r, p], dims[:, 2], out_z)):
            cell = torch.trunc((local + extent / 2) / (extent / size)).long()
            cells.append(cell.clamp(0, size - 1))
        voxel = (cells[0] * out_y + cells[1]) * out_z + cells[2]
        groups.append((r + start) * num_voxels + voxel)
        points.append(p)
    empty = torch.zeros(0, dtype=torch.long, device=pts.device)
    group, point = torch.cat(groups + [empty]), torch.cat(points + [empty])  # `empty`: no RoIs at all
    order = torch.sort(group, stable=True).indices  # keeps point order within a voxel
    group, point = group[order], point[order]
    total = rois.shape[0] * num_voxels
    count = torch.bincount(group, minlength=total)
    first = torch.cumsum(count, 0) - count
    keep = torch.arange(group.numel(), device=group.device) - first[group] < max_pts_each_voxel - 1
    group, point = group[keep], point[keep]
    return group, point, torch.bincount(group, minlength=total)


class RoIAwarePool3dFunction(Function):
    @staticmethod
    def forward(ctx, rois: torch.Tensor, pts: torch.Tensor, pts_feature: torch.Tensor, out_size,
                max_pts_each_voxel: int, pool_method: str) -> torch.Tensor:
        """rois (R, 7), pts (P, 3), pts_feature (P, C) -> pooled (R, out_x, out_y, out_z, C); empty voxels 0."""
        _check_last_dim(rois, 2, 7, "rois", "(R, 7) [x, y, z, dx, dy, dz, heading]")
        _check_last_dim(pts, 2, 3, "pts", "(P, 3)")
        if pool_method not in ("max", "avg"):
            raise ValueError(f"pool_method: expected 'max' or 'avg', got {pool_method!r}")
        size = (out_size,) * 3 if isinstance(out_size, int) else tuple(int(s) for s in out_size)
        if len(size) != 3:
            raise ValueError(f"out_size: expected an int or 3 ints, got {out_size!r}")
        group, point, count = _voxel_assignment(rois.float(), pts.float(), size, max_pts_each_voxel)
        channels = pts_feature.shape[1]
        values = pts_feature[point]  # (K, C)
        if pool_method == "max":
            pooled = pts_feature.new_full((count.numel(), channels), float("-inf"))
            pooled.scatter_reduce_(0, group[:, None].expand(-1, channels), values, reduce="amax")
            is_max = values == pooled[group]
            cand = torch.where(is_max, point[:, None], pts.shape[0])
            argmax = torch.full((count.numel(), channels), pts.shape[0], dtype=torch.long, device=pts.device)
            argmax.scatter_reduce_(0, group[:, None].expand(-1, channels), cand, reduce="amin")
            empty = argmax == pts.shape[0]
            pooled = torch.where(empty, 0.0, pooled)
            argmax = torch.where(empty, -1, argmax)
        else:
            pooled = pts_feature.new_zeros((count.numel(), channels)).index_add_(0, group, values)
            pooled = pooled / count.clamp(min=1)[:, None].to(pooled.dtype)
            argmax = None
        ctx.save_for_backward(group, point, count, argmax if argmax is not None else group)
        ctx.pool_method, ctx.num_pts = pool_method, pts.shape[0]
        return pooled.view(rois.shape[0], *size, channels)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        """grad_out (R, out_x, out_y, out_z, C) -> grad of pts_feature (P, C)."""
        group, point, count, argmax = ctx.saved_tensors
        channels = grad_out.shape[-1]
        grad_flat = grad_out.reshape(-1, channels)
        grad_in = grad_out.new_zeros((ctx.num_pts, channels))
        if ctx.pool_method == "max":
            valid = argmax >= 0
            channel = torch.arange(channels, device=grad_out.device).expand_as(argmax)
            grad_in.view(-1).index_add_(0, (argmax * channels + channel)[valid], grad_flat[valid])
        else:
            share = grad_flat[group] / count[group].clamp(min=1)[:, None].to(grad_out.dtype)
            grad_in.index_add_(0, point, share)
        return None, None, grad_in, None, None, None


class RoIAwarePool3d(nn.Module):
    def __init__(self, out_size, max_pts_each_voxel: int = 128):
        """out_size: int or (out_x, out_y, out_z) voxels per RoI; max_pts_each_voxel: cap (minus one) per voxel."""
        super().__init__()
        self.out_size = out_size
        self.max_pts_each_voxel = max_pts_each_voxel

    def forward(self, rois: torch.Tensor, pts: torch.Tensor, pts_feature: torch.Tensor,
                pool_method: str = "max") -> torch.Tensor:
        """rois (R, 7), pts (P, 3), pts_feature (P, C) -> (R, out_x, out_y, out_z, C)."""
        return RoIAwarePool3dFunction.apply(rois, pts, pts_feature, self.out_size, self.max_pts_each_voxel,
                                            pool_method)
