"""RoI point pooling (PointRCNN's RoI head), OpenPCDet's `roipoint_pool3d_utils` API in pure torch.

For every box, enlarged by `pool_extra_width`, the points inside (OpenPCDet's CUDA test, margin 1e-5)
are taken in index order, the first `num_sampled_points` of them, repeated cyclically to fill all
slots; a box without points gets zeros and pooled_empty_flag = 1.

CPU tensors (with numba, see `ops._numba`) scan the points of each box in index order and stop at
`num_sampled_points` hits (`_first_points_in_boxes`), with the inside test's float32 arithmetic of
`roiaware_pool3d_utils.box_local_coords` (rotation terms and half sizes computed by torch, the per-point
sub / mul / add / compare in the kernel), so the same points are picked without an (M, N) mask.
"""
from __future__ import annotations

from typing import Sequence, Tuple, Union

import numpy as np
import torch
import torch.nn as nn

from ...utils import box_utils
from .._numba import njit, use_kernels
from ..roiaware_pool3d.roiaware_pool3d_utils import GPU_MARGIN, points_in_boxes_mask


@njit(cache=True)
def _first_points_in_boxes(points: np.ndarray, boxes: np.ndarray, num_sampled_points: int):
    """points (N, 3) float32; boxes (M, 8) float32 [cx, cy, cz, cos, sin, half_x + margin, half_y + margin,
    half_z] -> (idx (M, num_sampled_points) int64 cyclic, count (M,) int64)."""
    num_boxes, num_points = boxes.shape[0], points.shape[0]
    idx = np.zeros((num_boxes, num_sampled_points), dtype=np.int64)
    count = np.zeros(num_boxes, dtype=np.int64)
    for m in range(num_boxes):
        cx, cy, cz, cosa, sina = boxes[m, 0], boxes[m, 1], boxes[m, 2], boxes[m, 3], boxes[m, 4]
        neg_sina = -sina
        found = 0
        for k in range(num_points):
            sx, sy, sz = points[k, 0] - cx, points[k, 1] - cy, points[k, 2] - cz
            local_x = sx * cosa + sy * neg_sina
            local_y = sx * sina + sy * cosa
            if abs(sz) <= boxes[m, 7] and abs(local_x) < boxes[m, 5] and abs(local_y) < boxes[m, 6]:
                idx[m, found] = k
                found += 1
                if found == num_sampled_points:
                    break
        count[m] = found
        for s in range(found, num_sampled_points):
            idx[m, s] = idx[m, s % found] if found > 0 else 0
    return idx, count


def first_points_in_boxes_cpu(points: torch.Tensor, boxes: torch.Tensor, num_sampled_points: int,
                              margin: float = GPU_MARGIN) -> Tuple[torch.Tensor, torch.Tensor]:
    """`first_points_cyclic(points_in_boxes_mask(points, boxes, margin), num_sampled_points)` by one numba
    scan: points (N, 3), boxes (M, 7) CPU -> (idx (M, num_sampled_points) long, count (M,) long)."""
    points, boxes = points[:, 0:3].float(), boxes[:, 0:7].float()
    heading = -boxes[:, 6]  # the rotation terms exactly as box_local_coords computes them
    table = torch.stack([boxes[:, 0], boxes[:, 1], boxes[:, 2], torch.cos(heading), torch.sin(heading),
                         boxes[:, 3] / 2 + margin, boxes[:, 4] / 2 + margin, boxes[:, 5] / 2], dim=1)
    idx, count = _first_points_in_boxes(np.ascontiguousarray(points.numpy()), np.ascontiguousarray(table.numpy()),
                                        int(num_sampled_points))
    return torch.from_numpy(idx), torch.from_numpy(count)


def first_points_cyclic(mask: torch.Tensor, num_sampled_points: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """Per row of mask (M, N): the first inside indices, repeated cyclically to num_sampled_points.

    Returns (idx (M, num_sampled_points) long, count (M,) inside points kept, capped).
    """
    num_boxes, num_points = mask.shape
    rank = mask.cumsum(dim=1)  # 1-based rank of each inside point
    count = rank[:, -1].clamp(max=num_sampled_points) if num_points > 0 else mask.new_zeros(num_boxes).long()
    column = torch.where(mask & (rank <= num_sampled_points), rank - 1, num_sampled_points)
    first = torch.zeros((num_boxes, num_sampled_points + 1), dtype=torch.long, device=mask.device)
    first.scatter_(1, column, torch.arange(num_points, device=mask.device).expand_as(column))
    slot = torch.arange(num_sampled_points, device=mask.device)
    cyclic = slot[None] % count.clamp(min=1)[:, None]  # slot k takes the (k mod count)-th point
    return first.gather(1, cyclic), count


class RoIPointPool3d(nn.Module):
    def __init__(self, num_sampled_points: int = 512, pool_extra_width: Union[float, Sequence[float]] = 1.0):
        super().__init__()
        self.num_sampled_points = num_sampled_points
        self.pool_extra_width = pool_extra_width

    def forward(self, points: torch.Tensor, point_features: torch.Tensor,
                boxes3d: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """points (B, N, 3), point_features (B, N, C), boxes3d (B, M, 7)
        -> pooled_features (B, M, num_sampled_points, 3 + C), pooled_empty_flag (B, M) int32."""
        if points.ndim != 3 or points.shape[2] != 3:
            raise ValueError(f"points: expected shape (B, N, 3), got {tuple(points.shape)}")
        if boxes3d.ndim != 3 or boxes3d.shape[2] != 7 or boxes3d.shape[0] != points.shape[0]:
            raise ValueError(f"boxes3d: expected shape ({points.shape[0]}, M, 7), got {tuple(boxes3d.shape)}")
        if point_features.shape[:2] != points.shape[:2]:
            raise ValueError(f"point_features: expected shape {tuple(points.shape[:2])} + (C,), "
                             f"got {tuple(point_features.shape)}")
        batch, num_boxes, channels = points.shape[0], boxes3d.shape[1], 3 + point_features.shape[2]
        if batch == 0:
            return (points.new_zeros((0, num_boxes, self.num_sampled_points, channels)),
                    torch.zeros((0, num_boxes), dtype=torch.int32, device=points.device))
        pooled, flags = [], []
        for b in range(batch):  # loop over frames
            boxes = box_utils.enlarge_box3d(boxes3d[b].float(), self.pool_extra_width)
            if points.device.type == "cpu" and use_kernels(points.device) and self.num_sampled_points > 0:
                idx, count = first_points_in_boxes_cpu(points[b], boxes, self.num_sampled_points)
            else:
                mask = points_in_boxes_mask(points[b], boxes, margin=GPU_MARGIN)  # (M, N)
                idx, count = first_points_cyclic(mask, self.num_sampled_points)
            frame = torch.cat([points[b], point_features[b].to(points.dtype)], dim=1)  # (N, 3 + C)
            empty = count == 0
            sampled = frame[idx] if frame.shape[0] > 0 else frame.new_zeros((*idx.shape, frame.shape[1]))
            pooled.append(torch.where(empty[:, None, None], 0.0, sampled))
            flags.append(empty.int())
        return torch.stack(pooled), torch.stack(flags)
