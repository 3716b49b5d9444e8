"""Voxel query and grouping on stacked frames, OpenPCDet's `pcdet/ops/pointnet2/pointnet2_stack/voxel_query_utils.py`
API (`VoxelQuery` / `voxel_query`, `VoxelQueryAndGrouping`) on the pure-torch kernel of `..voxel_query`.

The query returns rows of the stacked xyz table (what `point_indices` holds); `VoxelQueryAndGrouping` makes them
local to each centre's frame as OpenPCDet does (the stack grouping adds the frame offset back), and
`voxel_group_rows` gives the stacked rows directly, for channels-last callers.
"""
from __future__ import annotations

from typing import Sequence, Tuple

import torch
import torch.nn as nn
from torch.autograd import Function

from .. import voxel_query as kernels
from . import pointnet2_utils


class VoxelQuery(Function):
    @staticmethod
    def forward(ctx, max_range: Sequence[int], radius: float, nsample: int, xyz: torch.Tensor, new_xyz: torch.Tensor,
                new_coords: torch.Tensor, point_indices: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """max_range [z_range, y_range, x_range]; xyz (N1+N2.., 3), new_xyz (M1+M2.., 3), new_coords (M1+M2.., 4)
        [b, z, y, x], point_indices (B, Z, Y, X) stacked row of each voxel (-1: none)
        -> idx (M1+M2.., nsample) int32 stacked rows (0 for empty balls), empty_ball_mask (M1+M2..,) bool."""
        idx = kernels.voxel_query(max_range, radius, nsample, xyz.contiguous(), new_xyz.contiguous(),
                                  new_coords.contiguous(), point_indices.contiguous())
        empty_ball_mask = idx[:, 0] == -1
        idx[empty_ball_mask] = 0
        ctx.mark_non_differentiable(idx, empty_ball_mask)
        return idx, empty_ball_mask

    @staticmethod
    def backward(ctx, grad_idx=None, grad_mask=None):
        return None, None, None, None, None, None, None


voxel_query = VoxelQuery.apply


def frame_starts(xyz_batch_cnt: torch.Tensor, new_xyz_batch_cnt: torch.Tensor) -> torch.Tensor:
    """(M1+M2..,) long: the first stacked xyz row of each centre's frame."""
    counts = xyz_batch_cnt.long()
    starts = torch.cumsum(counts, dim=0) - counts  # (B,)
    frame = torch.repeat_interleave(torch.arange(counts.shape[0], device=counts.device), new_xyz_batch_cnt.long())
    return starts[frame]


class VoxelQueryAndGrouping(nn.Module):
    def __init__(self, max_range: Sequence[int], radius: float, nsample: int):
        """Voxel query over [z, y, x] ranges `max_range` within `radius`, `nsample` neighbours per centre."""
        super().__init__()
        self.max_range, self.radius, self.nsample = max_range, radius, nsample

    def _check(self, new_coords: torch.Tensor, xyz: torch.Tensor, xyz_batch_cnt: torch.Tensor,
               new_xyz_batch_cnt: torch.Tensor) -> None:
        if xyz.shape[0] != int(xyz_batch_cnt.sum()):
            raise ValueError(f"VoxelQueryAndGrouping: xyz has {xyz.shape[0]} rows, xyz_batch_cnt sums to "
                             f"{int(xyz_batch_cnt.sum())}")
        if new_coords.shape[0] != int(new_xyz_batch_cnt.sum()):
            raise ValueError(f"VoxelQueryAndGrouping: new_coords has {new_coords.shape[0]} rows, new_xyz_batch_cnt "
                             f"sums to {int(new_xyz_batch_cnt.sum())}")

    def forward(self, new_coords: torch.Tensor, xyz: torch.Tensor, xyz_batch_cnt: torch.Tensor, new_xyz: torch.Tensor,
                new_xyz_batch_cnt: torch.Tensor, features: torch.Tensor,
                voxel2point_indices: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """new_coords (M1+M2.., 4) [b, z, y, x], xyz (N1+N2.., 3), new_xyz (M1+M2.., 3), features (N1+N2.., C),
        voxel2point_indices (B, Z, Y, X) -> grouped_features (M, C, nsample), grouped_xyz (M, 3, nsample),
        empty_ball_mask (M,). Empty balls group row 0 of their frame (the caller zeroes them)."""
        self._check(new_coords, xyz, xyz_batch_cnt, new_xyz_batch_cnt)
        idx, empty_ball_mask = voxel_query(self.max_range, self.radius, self.nsample, xyz, new_xyz, new_coords,
                                           voxel2point_indices)
        local = idx.long() - frame_starts(xyz_batch_cnt, new_xyz_batch_cnt)[:, None]
        local = torch.where(empty_ball_mask[:, None], 0, local).int()  # (M, nsample) rows within the frame
        grouped_xyz = pointnet2_utils.grouping_operation(xyz, xyz_batch_cnt, local, new_xyz_batch_cnt)
        grouped_features = pointnet2_utils.grouping_operation(features, xyz_batch_cnt, local, new_xyz_batch_cnt)
        return grouped_features, grouped_xyz, empty_ball_mask

    def voxel_group_rows(self, new_coords: torch.Tensor, xyz: torch.Tensor, xyz_batch_cnt: torch.Tensor,
                         new_xyz: torch.Tensor, new_xyz_batch_cnt: torch.Tensor,
                         voxel2point_indices: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """The same query, channels-last: (stacked rows (M, nsample) long, empty_ball_mask (M,)). An empty ball's
        rows are its frame's first row, which is what `forward` groups for it."""
        self._check(new_coords, xyz, xyz_batch_cnt, new_xyz_batch_cnt)
        idx, empty_ball_mask = voxel_query(self.max_range, self.radius, self.nsample, xyz, new_xyz, new_coords,
                                           voxel2point_indices)
        starts = frame_starts(xyz_batch_cnt, new_xyz_batch_cnt)[:, None]
        rows = torch.where(empty_ball_mask[:, None], starts, idx.long())
        return rows.clamp(max=max(xyz.shape[0] - 1, 0)), empty_ball_mask
