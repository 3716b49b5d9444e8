"""RoI point pooling (PointRCNN's RoI head), OpenPCDet's `roipoint_pool3d_utils` API in pure torch.

For every box, enlarged by `pool_extra_width`, the points inside (OpenPCDet's CUDA test, margin 1e-5)
are taken in index order, the first `num_sampled_points` of them, repeated cyclically to fill all
slots; a box without points gets zeros and pooled_empty_flag = 1.
"""
from __future__ import annotations

from typing import Sequence, Tuple, Union

import torch
import torch.nn as nn

from ...utils import box_utils
from ..roiaware_pool3d.roiaware_pool3d_utils import GPU_MARGIN, points_in_boxes_mask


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
            mask = points_in_boxes_mask(points[b], boxes, margin=GPU_MARGIN)  # (M, N)
            idx, count = first_points_cyclic(mask, self.num_sampled_points)
            frame = torch.cat([points[b], point_features[b].to(points.dtype)], dim=1)  # (N, 3 + C)
            empty = count == 0
            sampled = frame[idx] if frame.shape[0] > 0 else frame.new_zeros((*idx.shape, frame.shape[1]))
            pooled.append(torch.where(empty[:, None, None], 0.0, sampled))
            flags.append(empty.int())
        return torch.stack(pooled), torch.stack(flags)
