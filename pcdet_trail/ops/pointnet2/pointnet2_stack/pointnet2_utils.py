"""PointNet++ ops on stacked frames (N1 + N2 + ..., ...), OpenPCDet's `pointnet2_stack.pointnet2_utils` API.

Frames are concatenated along dim 0 and described by `*_batch_cnt` (B,) counts. As in OpenPCDet:
ball-query indices are local to their frame (grouping adds the frame offset), while three_nn and
stack FPS return global (stacked) indices. Pure torch on the input's device; CPU tensors use the
numba / grid / cKDTree backends of `ops.neighbors` and `ops.pointnet2.sampling`.
"""
from __future__ import annotations

from typing import List, Optional, Sequence, Tuple, Union

import torch
import torch.nn as nn
from torch.autograd import Function

from ... import neighbors
from ..pointnet2_batch.pointnet2_utils import (  # noqa: F401  (OpenPCDet exports the padded FPS here too)
    FarthestPointSampling, farthest_point_sample, furthest_point_sample)
from ..sampling import check_fps_input, fps_frame_cpu, fps_torch


def _counts(batch_cnt: Union[torch.Tensor, Sequence[int]], total: int, name: str) -> List[int]:
    """Per-frame counts as ints, checked to add up to the stacked length."""
    counts = [int(c) for c in (batch_cnt.tolist() if isinstance(batch_cnt, torch.Tensor) else batch_cnt)]
    if any(c < 0 for c in counts) or sum(counts) != total:
        raise ValueError(f"{name}: counts {counts} must be >= 0 and add up to {total} stacked rows")
    return counts


def _paired_counts(cnt_a, total_a: int, name_a: str, cnt_b, total_b: int, name_b: str) -> Tuple[List[int], List[int]]:
    """Per-frame counts of two stacked tensors that must describe the same frames."""
    counts_a, counts_b = _counts(cnt_a, total_a, name_a), _counts(cnt_b, total_b, name_b)
    if len(counts_a) != len(counts_b):
        raise ValueError(f"{name_a} has {len(counts_a)} frames but {name_b} has {len(counts_b)}")
    return counts_a, counts_b


def _offsets(counts: List[int]) -> List[int]:
    starts = [0]
    for c in counts[:-1]:
        starts.append(starts[-1] + c)
    return starts


def _frame_of_rows(counts: List[int], device: torch.device) -> torch.Tensor:
    """(sum(counts),) frame index of every stacked row."""
    return torch.repeat_interleave(torch.arange(len(counts), device=device),
                                   torch.tensor(counts, dtype=torch.long, device=device))


class BallQuery(Function):
    @staticmethod
    def forward(ctx, radius: float, nsample: int, xyz: torch.Tensor, xyz_batch_cnt: torch.Tensor,
                new_xyz: torch.Tensor, new_xyz_batch_cnt: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """xyz (N1+N2.., 3), new_xyz (M1+M2.., 3) -> idx (M1+M2.., nsample) int32 local to each frame,
        empty_ball_mask (M1+M2..,) bool (rows of empty balls are all 0)."""
        n_counts, m_counts = _paired_counts(xyz_batch_cnt, xyz.shape[0], "xyz_batch_cnt",
                                            new_xyz_batch_cnt, new_xyz.shape[0], "new_xyz_batch_cnt")
        idx_parts, count_parts = [], []
        for n0, n, m0, m in zip(_offsets(n_counts), n_counts, _offsets(m_counts), m_counts):  # frames
            idx, count = neighbors.ball_query(xyz[n0:n0 + n], new_xyz[m0:m0 + m], radius, nsample)
            idx_parts.append(idx)
            count_parts.append(count)
        idx = torch.cat(idx_parts).int() if idx_parts else torch.zeros((0, nsample), dtype=torch.int32)
        empty = torch.cat(count_parts) == 0 if count_parts else torch.zeros(0, dtype=torch.bool)
        idx, empty = idx.to(xyz.device), empty.to(xyz.device)
        ctx.mark_non_differentiable(idx, empty)
        return idx, empty

    @staticmethod
    def backward(ctx, grad_idx=None, grad_mask=None):
        return None, None, None, None, None, None


ball_query = BallQuery.apply


class GroupingOperation(Function):
    @staticmethod
    def forward(ctx, features: torch.Tensor, features_batch_cnt: torch.Tensor,
                idx: torch.Tensor, idx_batch_cnt: torch.Tensor) -> torch.Tensor:
        """features (N1+N2.., C), idx (M1+M2.., nsample) local to each frame -> (M1+M2.., C, nsample)."""
        f_counts = _counts(features_batch_cnt, features.shape[0], "features_batch_cnt")
        i_counts = _counts(idx_batch_cnt, idx.shape[0], "idx_batch_cnt")
        starts = torch.tensor(_offsets(f_counts), dtype=torch.long, device=features.device)
        global_idx = idx.long() + starts[_frame_of_rows(i_counts, features.device)][:, None]  # (M, nsample)
        # Rows of a frame with no features (empty balls) point past it; clamp them into range.
        global_idx = global_idx.clamp(max=max(features.shape[0] - 1, 0))
        ctx.save_for_backward(global_idx)
        ctx.num_features = features.shape[0]
        if features.shape[0] == 0:
            return features.new_zeros((idx.shape[0], features.shape[1], idx.shape[1]))
        return features[global_idx].permute(0, 2, 1).contiguous()  # (M, C, nsample)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        """grad_out (M1+M2.., C, nsample) -> grad_features (N1+N2.., C)."""
        (global_idx,) = ctx.saved_tensors
        channels = grad_out.shape[1]
        grad = grad_out.new_zeros((ctx.num_features, channels))
        grad.index_add_(0, global_idx.reshape(-1), grad_out.permute(0, 2, 1).reshape(-1, channels))
        return grad, None, None, None


grouping_operation = GroupingOperation.apply


class QueryAndGroup(nn.Module):
    def __init__(self, radius: float, nsample: int, use_xyz: bool = True):
        """Stacked ball query of `radius` with `nsample` samples, then grouping of xyz offsets and features."""
        super().__init__()
        self.radius, self.nsample, self.use_xyz = radius, nsample, use_xyz

    def forward(self, xyz: torch.Tensor, xyz_batch_cnt: torch.Tensor, new_xyz: torch.Tensor,
                new_xyz_batch_cnt: torch.Tensor, features: Optional[torch.Tensor] = None):
        """-> (new_features (M1+M2.., 3 + C, nsample), idx (M1+M2.., nsample) int32); empty balls are zeros."""
        idx, empty_ball_mask = ball_query(self.radius, self.nsample, xyz, xyz_batch_cnt, new_xyz, new_xyz_batch_cnt)
        grouped_xyz = grouping_operation(xyz, xyz_batch_cnt, idx, new_xyz_batch_cnt)  # (M, 3, nsample)
        empty = empty_ball_mask[:, None, None]
        grouped_xyz = torch.where(empty, 0.0, grouped_xyz - new_xyz.unsqueeze(-1))
        if features is None:
            if not self.use_xyz:
                raise ValueError("QueryAndGroup: features is None and use_xyz is False, nothing to group")
            return grouped_xyz, idx
        grouped_features = torch.where(empty, 0.0, grouping_operation(features, xyz_batch_cnt, idx, new_xyz_batch_cnt))
        if self.use_xyz:
            return torch.cat([grouped_xyz, grouped_features], dim=1), idx
        return grouped_features, idx


class StackFarthestPointSampling(Function):
    @staticmethod
    def forward(ctx, xyz: torch.Tensor, xyz_batch_cnt: torch.Tensor,
                npoint: Union[int, List[int], torch.Tensor]) -> torch.Tensor:
        """xyz (N1+N2.., 3), npoint int / per-frame list / tensor -> (sum npoint,) int32 global indices."""
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise ValueError(f"xyz: expected a tensor of shape (N1 + N2 ..., 3), got {tuple(xyz.shape)}")
        n_counts = _counts(xyz_batch_cnt, xyz.shape[0], "xyz_batch_cnt")
        if isinstance(npoint, torch.Tensor):
            npoints = [int(v) for v in npoint.tolist()]
        elif isinstance(npoint, (list, tuple)):
            npoints = [int(v) for v in npoint]
        else:
            npoints = [int(npoint)] * len(n_counts)
        if len(npoints) != len(n_counts):
            raise ValueError(f"npoint: expected one count per frame ({len(n_counts)}), got {len(npoints)}")
        parts = []
        for start, n, m in zip(_offsets(n_counts), n_counts, npoints):  # loop over frames
            frame = xyz[start:start + n]
            check_fps_input(frame[None], m, name=f"xyz (frame starting at row {start})")
            local = fps_frame_cpu(frame, m) if xyz.device.type == "cpu" else fps_torch(frame[None], m)[0]
            parts.append(local.to(xyz.device).long() + start)
        idx = torch.cat(parts).int() if parts else torch.zeros(0, dtype=torch.int32, device=xyz.device)
        ctx.mark_non_differentiable(idx)
        return idx

    @staticmethod
    def backward(ctx, grad_idx=None):
        return None, None, None


stack_farthest_point_sample = StackFarthestPointSampling.apply


class ThreeNN(Function):
    @staticmethod
    def forward(ctx, unknown: torch.Tensor, unknown_batch_cnt: torch.Tensor, known: torch.Tensor,
                known_batch_cnt: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """unknown (N1+N2.., 3), known (M1+M2.., 3) -> dist (N.., 3) L2 distance, idx (N.., 3) int32 global."""
        u_counts, k_counts = _paired_counts(unknown_batch_cnt, unknown.shape[0], "unknown_batch_cnt",
                                            known_batch_cnt, known.shape[0], "known_batch_cnt")
        dist_parts, idx_parts = [], []
        for u0, u, k0, k in zip(_offsets(u_counts), u_counts, _offsets(k_counts), k_counts):  # frames
            dist2, idx = neighbors.knn(known[k0:k0 + k], unknown[u0:u0 + u], 3)
            dist_parts.append(dist2)
            idx_parts.append(idx + k0)
        dist2 = torch.cat(dist_parts) if dist_parts else unknown.new_zeros((0, 3))
        idx = torch.cat(idx_parts).int() if idx_parts else torch.zeros((0, 3), dtype=torch.int32)
        idx = idx.to(unknown.device)
        ctx.mark_non_differentiable(idx)
        return torch.sqrt(dist2.to(unknown.device)), idx

    @staticmethod
    def backward(ctx, grad_dist=None, grad_idx=None):
        return None, None, None, None


three_nn = ThreeNN.apply


class ThreeInterpolate(Function):
    @staticmethod
    def forward(ctx, features: torch.Tensor, idx: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """features (M1+M2.., C), idx (N1+N2.., 3) global, weight (N1+N2.., 3) -> (N1+N2.., C)."""
        if idx.ndim != 2 or idx.shape[1] != 3 or tuple(weight.shape) != tuple(idx.shape):
            raise ValueError(f"idx and weight: expected matching shapes (N, 3), got {tuple(idx.shape)} "
                             f"and {tuple(weight.shape)}")
        ctx.save_for_backward(idx, weight)
        ctx.num_known = features.shape[0]
        neighbours = features[idx.long()]  # (N, 3, C)
        return (neighbours * weight[..., None].to(features.dtype)).sum(dim=1)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        """grad_out (N1+N2.., C) -> grad_features (M1+M2.., C); like OpenPCDet, no weight gradient."""
        idx, weight = ctx.saved_tensors
        weighted = grad_out[:, None, :] * weight[..., None].to(grad_out.dtype)  # (N, 3, C)
        grad = grad_out.new_zeros((ctx.num_known, grad_out.shape[1]))
        grad.index_add_(0, idx.long().reshape(-1), weighted.reshape(-1, grad_out.shape[1]))
        return grad, None, None


three_interpolate = ThreeInterpolate.apply
