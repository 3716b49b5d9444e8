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
from ..shared_mlp import GroupedRows, RowMaker, projected_table, should_project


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


def global_group_index(num_rows: int, features_batch_cnt, idx: torch.Tensor, idx_batch_cnt) -> torch.Tensor:
    """Frame-local idx (M1+M2.., nsample) -> (M1+M2.., nsample) long rows of the stacked (N1+N2.., C) table.

    Rows of a frame with no points (empty balls) would point past it; they are clamped into range."""
    f_counts = _counts(features_batch_cnt, num_rows, "features_batch_cnt")
    i_counts = _counts(idx_batch_cnt, idx.shape[0], "idx_batch_cnt")
    starts = torch.tensor(_offsets(f_counts), dtype=torch.long, device=idx.device)
    global_idx = idx.long() + starts[_frame_of_rows(i_counts, idx.device)][:, None]  # (M, nsample)
    return global_idx.clamp(max=max(num_rows - 1, 0))


class GroupingOperation(Function):
    @staticmethod
    def forward(ctx, features: torch.Tensor, features_batch_cnt: torch.Tensor,
                idx: torch.Tensor, idx_batch_cnt: torch.Tensor) -> torch.Tensor:
        """features (N1+N2.., C), idx (M1+M2.., nsample) local to each frame -> (M1+M2.., C, nsample)."""
        global_idx = global_group_index(features.shape[0], features_batch_cnt, idx.to(features.device),
                                        idx_batch_cnt)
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

    def row_maker(self, xyz: torch.Tensor, xyz_batch_cnt: torch.Tensor, new_xyz: torch.Tensor,
                  new_xyz_batch_cnt: torch.Tensor, features: Optional[torch.Tensor] = None,
                  first_conv: Optional[nn.Module] = None, skip_empty: bool = False) -> GroupedRows:
        """The same grouping channels-last, made lazily: rows of M1+M2.. groups of nsample rows
        [xyz - centre, features] (3 + C channels), all zero for empty balls.

        With `first_conv` (the MLP's leading 1x1 conv) and enough feature channels, the rows are that conv's
        output instead, computed per point and gathered (`shared_mlp.projected_table`); empty balls then get
        the conv of zero rows (its bias, or 0). With `skip_empty` (eval: no batch statistics), only the
        non-empty balls are made (`GroupedRows.keep`); every empty ball has the same rows (`empty_rows`)."""
        idx, empty = ball_query(self.radius, self.nsample, xyz, xyz_batch_cnt, new_xyz, new_xyz_batch_cnt)
        if features is None and not self.use_xyz:
            raise ValueError("QueryAndGroup: features is None and use_xyz is False, nothing to group")
        global_idx = global_group_index(xyz.shape[0], xyz_batch_cnt, idx, new_xyz_batch_cnt)  # (M, nsample)
        num_centres, keep, centres = global_idx.shape[0], None, new_xyz
        if skip_empty and bool(empty.any()):
            keep = (~empty).nonzero().squeeze(1)  # (K,) the balls that hold points
            global_idx, centres, empty = global_idx[keep], new_xyz[keep], None
        if (first_conv is not None and self.use_xyz and features is not None and xyz.shape[0] > 0
                and should_project(xyz.shape[0], global_idx.numel(), features.shape[1])):
            table, w_xyz = projected_table(features, first_conv, 3)  # (N, C1), (C1, 3)
            zero_row = (first_conv.bias if first_conv.bias is not None else table.new_zeros(table.shape[1]))
            make_rows = _projected_rows(xyz, table, w_xyz, global_idx, centres, empty, zero_row, self.nsample)
            projected = True
        else:
            parts = ([xyz] if self.use_xyz else []) + ([features] if features is not None else [])
            table = torch.cat(parts, dim=1) if len(parts) > 1 else parts[0]  # (N1+N2.., 3 + C)
            zero_row = table.new_zeros(table.shape[1])
            make_rows = _plain_rows(table, global_idx, centres if self.use_xyz else None, empty, self.nsample)
            projected = False
        nsample, zero_row = self.nsample, zero_row.to(table.dtype)
        return GroupedRows(make_rows, global_idx.shape[0], nsample, table.shape[1], projected=projected, fresh=True,
                           keep=keep, total_groups=num_centres,
                           empty_rows=lambda: zero_row[None].expand(nsample, -1))


def _fill_empty(grouped: torch.Tensor, empty: Optional[torch.Tensor], value: Optional[torch.Tensor]) -> None:
    """Set the groups of grouped (G, nsample, C) flagged in empty (G,) to value (C,) (None: 0), in place."""
    if empty is None:
        return
    rows = empty.nonzero().squeeze(1)
    if rows.numel() == 0:
        return
    if value is None:
        grouped.index_fill_(0, rows, 0.0)
    else:
        grouped[rows] = value.to(grouped.dtype)


def _plain_rows(table: torch.Tensor, global_idx: torch.Tensor, centres: Optional[torch.Tensor],
                empty: Optional[torch.Tensor], nsample: int) -> RowMaker:
    """Rows [xyz - centre (when centres is given), features] of groups g0..g1-1; empty groups are zeros."""
    channels = table.shape[1]

    def make_rows(g0: int, g1: int) -> torch.Tensor:
        if table.shape[0] == 0:
            return table.new_zeros(((g1 - g0) * nsample, channels))
        rows = table.index_select(0, global_idx[g0:g1].reshape(-1))  # ((g1 - g0) * nsample, 3 + C)
        grouped = rows.view(g1 - g0, nsample, channels)
        if centres is not None:
            grouped[:, :, 0:3] -= centres[g0:g1, None, :]
        _fill_empty(grouped, empty[g0:g1] if empty is not None else None, None)
        return rows
    return make_rows


def _projected_rows(xyz: torch.Tensor, table: torch.Tensor, w_xyz: torch.Tensor, global_idx: torch.Tensor,
                    centres: torch.Tensor, empty: Optional[torch.Tensor], zero_row: torch.Tensor,
                    nsample: int) -> RowMaker:
    """First-conv outputs table[idx] + (xyz[idx] - centre) @ w_xyz^T of groups g0..g1-1; empty groups get zero_row."""
    def make_rows(g0: int, g1: int) -> torch.Tensor:
        rows_idx = global_idx[g0:g1].reshape(-1)
        offsets = xyz.index_select(0, rows_idx).view(g1 - g0, nsample, 3) - centres[g0:g1, None, :]
        rows = table.index_select(0, rows_idx)  # (r, C1), bf16 under autocast
        rows.addmm_(offsets.view(-1, 3).to(rows.dtype), w_xyz.t())
        _fill_empty(rows.view(g1 - g0, nsample, -1), empty[g0:g1] if empty is not None else None,
                    zero_row if bool(zero_row.any()) else None)
        return rows
    return make_rows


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
