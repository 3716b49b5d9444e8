"""PointNet++ ops on padded batches (B, N, ...), OpenPCDet's `pointnet2_batch.pointnet2_utils` API.

Same names, signatures, dtypes (int32 indices) and return conventions as the CUDA extension, in
pure torch on the input's device (numba / grid search for FPS and ball query on CPU tensors).
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch
import torch.nn as nn
from torch.autograd import Function

from ... import neighbors
from ..ball_query_scan import ball_query_scan, scan_applies
from ..sampling import furthest_point_sample_batch
from ..shared_mlp import GroupedRows, projected_table, should_project


def _check_ndim(tensor: torch.Tensor, ndim: int, name: str, layout: str) -> None:
    if not isinstance(tensor, torch.Tensor) or tensor.ndim != ndim:
        shape = tuple(tensor.shape) if isinstance(tensor, torch.Tensor) else type(tensor).__name__
        raise ValueError(f"{name}: expected a tensor of shape {layout}, got {shape}")


class FarthestPointSampling(Function):
    @staticmethod
    def forward(ctx, xyz: torch.Tensor, npoint: int) -> torch.Tensor:
        """xyz (B, N, 3) -> (B, npoint) int32 indices of the iteratively farthest points."""
        idx = furthest_point_sample_batch(xyz, npoint)
        ctx.mark_non_differentiable(idx)
        return idx

    @staticmethod
    def backward(ctx, grad_idx=None):
        return None, None


farthest_point_sample = furthest_point_sample = FarthestPointSampling.apply


def _gather_last(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """features (B, C, N) gathered at idx (B, ...) along N -> (B, C, ...)."""
    batch, channels = features.shape[:2]
    flat = idx.reshape(batch, 1, -1).long().expand(batch, channels, -1)
    return torch.gather(features, 2, flat).view(batch, channels, *idx.shape[1:])


def _scatter_last(grad: torch.Tensor, idx: torch.Tensor, num_points: int) -> torch.Tensor:
    """Adjoint of `_gather_last`: grad (B, C, ...) summed back into (B, C, N)."""
    batch, channels = grad.shape[:2]
    flat = idx.reshape(batch, 1, -1).long().expand(batch, channels, -1)
    out = grad.new_zeros((batch, channels, num_points))
    return out.scatter_add_(2, flat, grad.reshape(batch, channels, -1))


class _GatherLastDim(Function):
    """features (B, C, N) indexed along N by idx (B, ...) -> (B, C, ...); the gradient sums back into N."""

    idx_ndim, idx_layout = 2, "(B, npoint)"  # set by each subclass

    @classmethod
    def forward(cls, ctx, features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        _check_ndim(features, 3, "features", "(B, C, N)")
        _check_ndim(idx, cls.idx_ndim, "idx", cls.idx_layout)
        ctx.save_for_backward(idx)
        ctx.num_points = features.shape[2]
        return _gather_last(features, idx)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        (idx,) = ctx.saved_tensors
        return _scatter_last(grad_out, idx, ctx.num_points), None


class GatherOperation(_GatherLastDim):
    """features (B, C, N), idx (B, npoint) -> (B, C, npoint)."""

    idx_ndim, idx_layout = 2, "(B, npoint)"


gather_operation = GatherOperation.apply


class ThreeNN(Function):
    @staticmethod
    def forward(ctx, unknown: torch.Tensor, known: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """unknown (B, N, 3), known (B, M, 3) -> dist (B, N, 3) L2 distance (not squared), idx (B, N, 3) int32."""
        _check_ndim(unknown, 3, "unknown", "(B, N, 3)")
        _check_ndim(known, 3, "known", "(B, M, 3)")
        results = [neighbors.knn(known[b], unknown[b], 3) for b in range(unknown.shape[0])]  # loop over frames
        if results:
            dist2 = torch.stack([d for d, _ in results]).to(unknown.device)
            idx = torch.stack([i for _, i in results]).to(unknown.device).int()
        else:
            dist2 = unknown.new_zeros((0, unknown.shape[1], 3))
            idx = torch.zeros((0, unknown.shape[1], 3), dtype=torch.int32, device=unknown.device)
        ctx.mark_non_differentiable(idx)
        return torch.sqrt(dist2), idx

    @staticmethod
    def backward(ctx, grad_dist=None, grad_idx=None):
        return None, None


three_nn = ThreeNN.apply


def _interpolate(features: torch.Tensor, idx: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """sum_k features[:, :, idx[..., k]] * weight[..., k]: (B, C, M), (B, n, 3) -> (B, C, n)."""
    neighbours = _gather_last(features, idx)  # (B, C, n, 3)
    return (neighbours * weight[:, None].to(features.dtype)).sum(dim=3)


class ThreeInterpolate(Function):
    @staticmethod
    def forward(ctx, features: torch.Tensor, idx: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """features (B, C, M), idx (B, n, 3), weight (B, n, 3) -> (B, C, n) weighted sum of 3 neighbours."""
        _check_ndim(features, 3, "features", "(B, C, M)")
        _check_ndim(idx, 3, "idx", "(B, n, 3)")
        _check_ndim(weight, 3, "weight", "(B, n, 3)")
        ctx.save_for_backward(idx, weight)
        ctx.num_known = features.shape[2]
        return _interpolate(features, idx, weight)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        """grad_out (B, C, n) -> grad_features (B, C, M); like OpenPCDet, no gradient for the weights."""
        idx, weight = ctx.saved_tensors
        weighted = grad_out[..., None] * weight[:, None].to(grad_out.dtype)  # (B, C, n, 3)
        return _scatter_last(weighted, idx, ctx.num_known), None, None


three_interpolate = ThreeInterpolate.apply


class GroupingOperation(_GatherLastDim):
    """features (B, C, N), idx (B, npoint, nsample) -> (B, C, npoint, nsample)."""

    idx_ndim, idx_layout = 3, "(B, npoint, nsample)"


grouping_operation = GroupingOperation.apply


class BallQuery(Function):
    @staticmethod
    def forward(ctx, radius: float, nsample: int, xyz: torch.Tensor, new_xyz: torch.Tensor) -> torch.Tensor:
        """xyz (B, N, 3), new_xyz (B, npoint, 3) -> idx (B, npoint, nsample) int32.

        The first nsample points in index order with d^2 < radius^2, padded with the first one found;
        all 0 for an empty ball.
        """
        _check_ndim(xyz, 3, "xyz", "(B, N, 3)")
        _check_ndim(new_xyz, 3, "new_xyz", "(B, npoint, 3)")
        if xyz.shape[2] != 3 or new_xyz.shape[2] != 3 or xyz.shape[0] != new_xyz.shape[0]:
            raise ValueError(f"ball_query: expected xyz (B, N, 3) and new_xyz (B, npoint, 3), got "
                             f"{tuple(xyz.shape)} and {tuple(new_xyz.shape)}")
        if scan_applies(xyz) and xyz.shape[0] > 0:  # small frames: one numba scan over all of them
            idx = ball_query_scan(radius, nsample, xyz, new_xyz)
        else:
            rows = [neighbors.ball_query(xyz[b], new_xyz[b], radius, nsample)[0] for b in range(xyz.shape[0])]
            idx = (torch.stack(rows).to(xyz.device).int() if rows else
                   torch.zeros((0, new_xyz.shape[1], nsample), dtype=torch.int32, device=xyz.device))
        ctx.mark_non_differentiable(idx)
        return idx

    @staticmethod
    def backward(ctx, grad_idx=None):
        return None, None, None, None


ball_query = BallQuery.apply


class QueryAndGroup(nn.Module):
    def __init__(self, radius: float, nsample: int, use_xyz: bool = True):
        """Ball query of `radius` with `nsample` samples, then grouping of xyz offsets and features."""
        super().__init__()
        self.radius, self.nsample, self.use_xyz = radius, nsample, use_xyz

    def forward(self, xyz: torch.Tensor, new_xyz: torch.Tensor,
                features: Optional[torch.Tensor] = None) -> torch.Tensor:
        """xyz (B, N, 3), new_xyz (B, npoint, 3), features (B, C, N) -> (B, 3 + C, npoint, nsample)."""
        idx = ball_query(self.radius, self.nsample, xyz, new_xyz)
        grouped_xyz = grouping_operation(xyz.transpose(1, 2).contiguous(), idx)  # (B, 3, npoint, nsample)
        grouped_xyz = grouped_xyz - new_xyz.transpose(1, 2).unsqueeze(-1)
        if features is None:
            if not self.use_xyz:
                raise ValueError("QueryAndGroup: features is None and use_xyz is False, nothing to group")
            return grouped_xyz
        grouped_features = grouping_operation(features, idx)  # (B, C, npoint, nsample)
        if self.use_xyz:
            return torch.cat([grouped_xyz, grouped_features], dim=1)
        return grouped_features

    def row_maker(self, xyz: torch.Tensor, new_xyz: torch.Tensor, features_cl: Optional[torch.Tensor] = None,
                  first_conv: Optional[nn.Module] = None) -> GroupedRows:
        """The same grouping channels-last, made lazily: xyz (B, N, 3), new_xyz (B, npoint, 3), features_cl
        (B, N, C) -> rows of B * npoint groups of nsample rows [xyz - centre, features] (3 + C channels).

        With `first_conv` (the MLP's leading 1x1 conv) and enough feature channels, the rows are that conv's
        output instead, computed per point and gathered (`shared_mlp.projected_table`)."""
        idx = ball_query(self.radius, self.nsample, xyz, new_xyz)  # (B, npoint, nsample)
        offsets = torch.arange(xyz.shape[0], device=xyz.device) * xyz.shape[1]
        flat_idx = (idx.long() + offsets[:, None, None]).view(-1, self.nsample)  # (B * npoint, nsample)
        centres = new_xyz.reshape(-1, 3)  # (B * npoint, 3)
        nsample = self.nsample
        if (first_conv is not None and self.use_xyz and features_cl is not None
                and should_project(xyz.shape[0] * xyz.shape[1], flat_idx.numel(), features_cl.shape[2])):
            table, w_xyz = projected_table(features_cl.reshape(-1, features_cl.shape[2]), first_conv, 3)
            points = xyz.reshape(-1, 3)

            def make_projected(g0: int, g1: int) -> torch.Tensor:
                rows_idx = flat_idx[g0:g1].reshape(-1)
                offsets_xyz = points.index_select(0, rows_idx).view(g1 - g0, nsample, 3) - centres[g0:g1, None, :]
                rows = table.index_select(0, rows_idx)  # ((g1 - g0) * nsample, C1)
                return rows.addmm_(offsets_xyz.view(-1, 3).to(rows.dtype), w_xyz.t())  # rows: bf16 under autocast
            return GroupedRows(make_projected, flat_idx.shape[0], nsample, table.shape[1], projected=True, fresh=True)

        table = row_table(xyz, features_cl, self.use_xyz)  # (B * N, 3 + C)
        subtract = self.use_xyz

        def make_rows(g0: int, g1: int) -> torch.Tensor:
            rows = table.index_select(0, flat_idx[g0:g1].reshape(-1))  # ((g1 - g0) * nsample, 3 + C)
            if subtract:
                rows.view(g1 - g0, nsample, -1)[:, :, 0:3] -= centres[g0:g1, None, :]
            return rows
        return GroupedRows(make_rows, flat_idx.shape[0], nsample, table.shape[1], fresh=True)


def row_table(xyz: torch.Tensor, features_cl: Optional[torch.Tensor], use_xyz: bool) -> torch.Tensor:
    """Per-point rows (B * N, [3 +] C) of xyz (B, N, 3) and features_cl (B, N, C), in OpenPCDet's channel
    order (xyz first)."""
    if features_cl is None:
        if not use_xyz:
            raise ValueError("QueryAndGroup: features is None and use_xyz is False, nothing to group")
        return xyz.reshape(-1, 3)
    if features_cl.shape[:2] != xyz.shape[:2]:
        raise ValueError(f"features: expected shape {tuple(xyz.shape[:2])} + (C,) channels-last, "
                         f"got {tuple(features_cl.shape)}")
    if use_xyz:
        return torch.cat([xyz, features_cl], dim=2).view(-1, 3 + features_cl.shape[2])
    return features_cl.reshape(-1, features_cl.shape[2])


class GroupAll(nn.Module):
    def __init__(self, use_xyz: bool = True):
        """Group every point into one set (the last, global SA layer)."""
        super().__init__()
        self.use_xyz = use_xyz

    def forward(self, xyz: torch.Tensor, new_xyz: Optional[torch.Tensor] = None,
                features: Optional[torch.Tensor] = None) -> torch.Tensor:
        """xyz (B, N, 3), new_xyz ignored, features (B, C, N) -> (B, 3 + C, 1, N)."""
        grouped_xyz = xyz.transpose(1, 2).unsqueeze(2)  # (B, 3, 1, N)
        if features is None:
            return grouped_xyz
        grouped_features = features.unsqueeze(2)  # (B, C, 1, N)
        if self.use_xyz:
            return torch.cat([grouped_xyz, grouped_features], dim=1)
        return grouped_features

    def row_maker(self, xyz: torch.Tensor, new_xyz: Optional[torch.Tensor] = None,
                  features_cl: Optional[torch.Tensor] = None, first_conv: Optional[nn.Module] = None) -> GroupedRows:
        """Channels-last: (make_rows, B, N, 3 + C); make_rows(g0, g1) gives the rows of frames g0..g1-1."""
        table = row_table(xyz, features_cl, self.use_xyz) if features_cl is not None else xyz.reshape(-1, 3)
        num_points = xyz.shape[1]

        def make_rows(g0: int, g1: int) -> torch.Tensor:
            return table[g0 * num_points:g1 * num_points]
        return GroupedRows(make_rows, xyz.shape[0], num_points, table.shape[1])
