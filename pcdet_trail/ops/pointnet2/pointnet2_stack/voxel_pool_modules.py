"""`NeighborVoxelSAModuleMSG`: Voxel R-CNN's voxel RoI pooling layer (OpenPCDet's
`pcdet/ops/pointnet2/pointnet2_stack/voxel_pool_modules.py`).

Per scale k: the voxel features go through `mlps_in[k]` (Conv1d 1x1 + BN1d) once per voxel; each centre's
neighbour voxels (`voxel_query_utils`, a voxel-table query) are gathered, their offsets to the centre go
through `mlps_pos[k]` (Conv2d 1x1 + BN2d), the two are added, ReLU, max (or mean) over the neighbours, then
`mlps_out[k]` (Conv1d 1x1 + BN1d + ReLU). Empty balls get zero features and zero offsets, so their output is
the BN shifts carried through the MLPs, as in OpenPCDet. The scales' outputs are concatenated.

The modules and state_dict layout are OpenPCDet's (`groupers`, `mlps_in`, `mlps_pos`, `mlps_out`, `relu`);
the layers run channels-last on (rows, channels): the 1x1 convolutions as matrix products, an eval BatchNorm
as its per-channel affine map (`..shared_mlp.batch_norm_rows`). A BatchNorm that needs batch statistics runs
on the channels-first (1, C, rows) layout that OpenPCDet's tensors have: torch's CPU kernel for (rows, C)
inputs accumulates the variance less precisely (measured on 50 000 rows whose mean lies 100 .. 10 000 standard
deviations from 0: relative errors of 2e-4 .. 4e-3 in the normalized output, against 4e-6 .. 3e-4 channels-first).
"""
from __future__ import annotations

from typing import List, Optional, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.autograd import Function
from torch.nn.modules.batchnorm import _BatchNorm

from .. import shared_mlp as mlp_rows
from . import voxel_query_utils


def batch_norm_channels_first(bn: _BatchNorm, rows: torch.Tensor) -> torch.Tensor:
    """`bn` (BatchNorm1d/2d with batch statistics) on rows (R, C) laid out as (1, C, R) -> (R, C); the bookkeeping
    of `_BatchNorm.forward` (num_batches_tracked, momentum None = cumulative average). BatchNorm2d's statistics
    over (1, C, R, 1) are those of (1, C, R); the 3-D layout also avoids torch 2.13's CPU batch_norm backward,
    which returns wrong input gradients for a (1, C, R, 1) input whose output gradient arrives transposed."""
    factor = 0.0 if bn.momentum is None else bn.momentum
    if bn.training and bn.track_running_stats and bn.num_batches_tracked is not None:
        bn.num_batches_tracked.add_(1)
        factor = 1.0 / float(bn.num_batches_tracked) if bn.momentum is None else bn.momentum
    keep_running = not bn.training or bn.track_running_stats
    out = F.batch_norm(rows.t().contiguous().unsqueeze(0), bn.running_mean if keep_running else None,
                       bn.running_var if keep_running else None, bn.weight, bn.bias, True, factor, bn.eps)
    return out[0].t()  # (R, C)


BLOCK_ROWS = 4096  # rows per partial product of a weight gradient


class BlockedLinear(Function):
    """`F.linear` whose weight gradient g^T x is summed block by block of BLOCK_ROWS rows. One float32 product over
    the ~10^6 (centre, neighbour) rows of a training batch rounds far worse (measured on 864 000 rows x 3 -> 32:
    2e-5 relative against 1e-6 in blocks of 4096, which is what OpenPCDet's conv2d backward reaches)."""

    @staticmethod
    def forward(ctx, rows: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor]) -> torch.Tensor:
        ctx.save_for_backward(rows, weight)
        ctx.has_bias = bias is not None
        return F.linear(rows, weight, bias)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        rows, weight = ctx.saved_tensors
        grad_rows = grad @ weight if ctx.needs_input_grad[0] else None
        grad_weight = None
        if ctx.needs_input_grad[1]:
            grad_weight = weight.new_zeros(weight.shape)
            for start in range(0, rows.shape[0], BLOCK_ROWS):
                grad_weight += grad[start:start + BLOCK_ROWS].t() @ rows[start:start + BLOCK_ROWS]
        grad_bias = grad.sum(dim=0) if ctx.has_bias and ctx.needs_input_grad[2] else None
        return grad_rows, grad_weight, grad_bias


def linear_rows(conv: nn.Module, rows: torch.Tensor) -> torch.Tensor:
    """A 1x1 conv on rows (R, C_in) -> (R, C_out); `BlockedLinear` when a weight gradient is wanted."""
    weight = mlp_rows.linear_weight(conv)
    if torch.is_grad_enabled() and weight.requires_grad:
        return BlockedLinear.apply(rows, weight, conv.bias)
    return F.linear(rows, weight, conv.bias)


def run_layers(layers: nn.Sequential, rows: torch.Tensor) -> torch.Tensor:
    """A [1x1 Conv, BatchNorm, ReLU]* stack on rows (R, C_in) -> (R, C_out)."""
    for layer in layers:
        if isinstance(layer, (nn.Conv1d, nn.Conv2d)):
            rows = linear_rows(layer, rows)
        elif isinstance(layer, _BatchNorm):
            rows = mlp_rows.batch_norm_rows(layer, rows) if mlp_rows.uses_running_stats(layer) else \
                batch_norm_channels_first(layer, rows)
        elif isinstance(layer, nn.ReLU):
            rows = torch.relu(rows)
        else:
            raise TypeError(f"NeighborVoxelSAModuleMSG: unexpected layer {type(layer).__name__}")
    return rows


class NeighborVoxelSAModuleMSG(nn.Module):
    def __init__(self, *, query_ranges: Sequence[Sequence[int]], radii: Sequence[float], nsamples: Sequence[int],
                 mlps: Sequence[Sequence[int]], use_xyz: bool = True, pool_method: str = 'max_pool'):
        """mlps[k] = [C_in, C_mid, C_out] of scale k; query_ranges[k] = [z_range, y_range, x_range] in voxels."""
        super().__init__()
        if not len(query_ranges) == len(nsamples) == len(mlps) == len(radii):
            raise ValueError(f"NeighborVoxelSAModuleMSG: query_ranges, radii, nsamples and mlps need one entry per "
                             f"scale, got {len(query_ranges)}, {len(radii)}, {len(nsamples)} and {len(mlps)}")
        if pool_method not in ('max_pool', 'avg_pool'):
            raise ValueError(f"NeighborVoxelSAModuleMSG: pool_method must be 'max_pool' or 'avg_pool', "
                             f"got {pool_method!r}")
        self.groupers = nn.ModuleList()
        self.mlps_in = nn.ModuleList()
        self.mlps_pos = nn.ModuleList()
        self.mlps_out = nn.ModuleList()
        for max_range, radius, nsample, spec in zip(query_ranges, radii, nsamples, mlps):
            if len(spec) != 3:
                raise ValueError(f"NeighborVoxelSAModuleMSG: each mlp is [C_in, C_mid, C_out], got {list(spec)}")
            self.groupers.append(voxel_query_utils.VoxelQueryAndGrouping(max_range, radius, nsample))
            c_in, c_mid, c_out = spec
            self.mlps_in.append(nn.Sequential(nn.Conv1d(c_in, c_mid, kernel_size=1, bias=False), nn.BatchNorm1d(c_mid)))
            self.mlps_pos.append(nn.Sequential(nn.Conv2d(3, c_mid, kernel_size=1, bias=False), nn.BatchNorm2d(c_mid)))
            self.mlps_out.append(nn.Sequential(nn.Conv1d(c_mid, c_out, kernel_size=1, bias=False),
                                               nn.BatchNorm1d(c_out), nn.ReLU()))
        self.relu = nn.ReLU()
        self.pool_method = pool_method
        self.init_weights()

    def init_weights(self) -> None:
        """Kaiming-normal convs, unit/zero BN (OpenPCDet's init for this module)."""
        for m in self.modules():
            if isinstance(m, (nn.Conv1d, nn.Conv2d)):
                nn.init.kaiming_normal_(m.weight)
                if m.bias is not None:
                    nn.init.constant_(m.bias, 0)
            if isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
                nn.init.constant_(m.weight, 1.0)
                nn.init.constant_(m.bias, 0)

    def _pool(self, rows: torch.Tensor, nsample: int) -> torch.Tensor:
        """(M * nsample, C) -> (M, C) over each centre's neighbours. The max's gradient goes to the first maximum
        (as max_pool2d's; amax would split it between ties, and a padded ball repeats its first neighbour)."""
        grouped = rows.view(-1, nsample, rows.shape[-1])
        return grouped.max(dim=1).values if self.pool_method == 'max_pool' else grouped.mean(dim=1)

    def _one_scale(self, k: int, xyz: torch.Tensor, xyz_batch_cnt: torch.Tensor, new_xyz: torch.Tensor,
                   new_xyz_batch_cnt: torch.Tensor, new_coords_zyx: torch.Tensor, features: torch.Tensor,
                   voxel2point_indices: torch.Tensor) -> torch.Tensor:
        """Scale k -> (M, mlps[k][-1])."""
        grouper = self.groupers[k]
        features_in = run_layers(self.mlps_in[k], features)  # (N, C_mid)
        rows, empty = grouper.voxel_group_rows(new_coords_zyx, xyz, xyz_batch_cnt, new_xyz, new_xyz_batch_cnt,
                                               voxel2point_indices)  # (M, nsample), (M,)
        empty = empty[:, None, None]
        grouped = torch.where(empty, 0.0, features_in[rows])  # (M, nsample, C_mid)
        offsets = torch.where(empty, 0.0, xyz[rows] - new_xyz[:, None, :])  # (M, nsample, 3)
        position = run_layers(self.mlps_pos[k], offsets.view(-1, 3))  # (M * nsample, C_mid)
        combined = self.relu(grouped.view(-1, grouped.shape[-1]) + position)
        pooled = self._pool(combined, grouper.nsample)  # (M, C_mid)
        return run_layers(self.mlps_out[k], pooled)  # (M, C_out)

    def forward(self, xyz: torch.Tensor, xyz_batch_cnt: torch.Tensor, new_xyz: torch.Tensor,
                new_xyz_batch_cnt: torch.Tensor, new_coords: torch.Tensor, features: torch.Tensor,
                voxel2point_indices: torch.Tensor) -> torch.Tensor:
        """xyz (N1+N2.., 3) voxel centres, features (N1+N2.., C_in), new_xyz (M1+M2.., 3) centres with voxel cells
        new_coords (M1+M2.., 4) [b, x, y, z], voxel2point_indices (B, Z, Y, X) -> (M1+M2.., sum_k mlps[k][-1])."""
        new_coords_zyx = new_coords[:, [0, 3, 2, 1]].contiguous()  # [b, z, y, x], the query's order
        outputs: List[torch.Tensor] = [
            self._one_scale(k, xyz, xyz_batch_cnt, new_xyz, new_xyz_batch_cnt, new_coords_zyx, features,
                            voxel2point_indices) for k in range(len(self.groupers))]
        return torch.cat(outputs, dim=1)
