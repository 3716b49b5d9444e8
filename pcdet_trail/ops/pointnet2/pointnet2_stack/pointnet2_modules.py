"""Stacked-batch PointNet++ modules (PV-RCNN's VoxelSetAbstraction and RoI-grid pooling).

Constructor signatures and state_dict layout follow OpenPCDet: `mlps.<scale>.<j>` = Conv2d(1x1, no
bias), BatchNorm2d, ReLU repeated; StackPointnetFPModule has `mlp.<j>`. Unlike OpenPCDet, neither the
caller's `mlps` lists nor the cfg passed to `build_local_aggregation_module` are modified in place,
so a model can be built twice from one cfg.

The shared MLPs run channels-last on one row per (centre, sample) (`..shared_mlp`, chunked in eval), so the
stacked (M, C) features never go through a (1, C, M, nsample) layout.
"""
from __future__ import annotations

from typing import List, Optional, Tuple

import torch
import torch.nn as nn

from .. import shared_mlp as mlp_rows
from ..pointnet2_batch.pointnet2_modules import shared_mlp
from . import pointnet2_utils


def build_local_aggregation_module(input_channels: int, config) -> Tuple[nn.Module, int]:
    """(StackSAModuleMSG built from config.MLPS / POOL_RADIUS / NSAMPLE, its output channels).

    Each scale's MLP gets `input_channels` prepended, as in OpenPCDet.
    """
    name = config.get("NAME", "StackSAModuleMSG")
    if name != "StackSAModuleMSG":
        raise ValueError(f"local aggregation NAME: only 'StackSAModuleMSG' is available, got {name!r}")
    mlps = [[input_channels] + list(spec) for spec in config.MLPS]
    layer = StackSAModuleMSG(radii=config.POOL_RADIUS, nsamples=config.NSAMPLE, mlps=mlps,
                             use_xyz=True, pool_method="max_pool")
    return layer, sum(spec[-1] for spec in mlps)


class StackSAModuleMSG(nn.Module):
    """Multi-scale set abstraction of stacked frames around given centres (no sampling inside)."""

    def __init__(self, *, radii: List[float], nsamples: List[int], mlps: List[List[int]],
                 use_xyz: bool = True, pool_method: str = "max_pool"):
        """mlps[k] = [C_in, ..., C_out] of scale k (C_in without xyz; 3 is added when use_xyz)."""
        super().__init__()
        if not len(radii) == len(nsamples) == len(mlps):
            raise ValueError(f"radii, nsamples and mlps need one entry per scale, got "
                             f"{len(radii)}, {len(nsamples)} and {len(mlps)}")
        self.groupers = nn.ModuleList()
        self.mlps = nn.ModuleList()
        for radius, nsample, spec in zip(radii, nsamples, mlps):
            self.groupers.append(pointnet2_utils.QueryAndGroup(radius, nsample, use_xyz=use_xyz))
            channels = list(spec)
            if use_xyz:
                channels[0] += 3
            self.mlps.append(shared_mlp(channels))
        self.pool_method = pool_method
        self.init_weights()

    def init_weights(self) -> None:
        """Kaiming-normal convs, unit/zero BN (OpenPCDet's init for this module)."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight)
                if m.bias is not None:
                    nn.init.constant_(m.bias, 0)
            if isinstance(m, nn.BatchNorm2d):
                nn.init.constant_(m.weight, 1.0)
                nn.init.constant_(m.bias, 0)

    def forward(self, xyz: torch.Tensor, xyz_batch_cnt: torch.Tensor, new_xyz: torch.Tensor,
                new_xyz_batch_cnt: torch.Tensor, features: Optional[torch.Tensor] = None,
                empty_voxel_set_zeros: bool = True) -> Tuple[torch.Tensor, torch.Tensor]:
        """xyz (N1+N2.., 3), new_xyz (M1+M2.., 3), features (N1+N2.., C)
        -> new_xyz (M1+M2.., 3), new_features (M1+M2.., sum_k mlps[k][-1])."""
        makers = [grouper.row_maker(xyz, xyz_batch_cnt, new_xyz, new_xyz_batch_cnt, features,
                                    first_conv=mlp_rows.first_conv(mlp), skip_empty=mlp_rows.can_chunk(mlp))
                  for grouper, mlp in zip(self.groupers, self.mlps)]
        widths = [mlp_rows.out_width(mlp, maker.channels) for mlp, maker in zip(self.mlps, makers)]
        out = None
        if all(mlp_rows.can_chunk(mlp) for mlp in self.mlps):  # eval: every scale writes into its columns
            dtype = torch.promote_types(xyz.dtype, features.dtype) if features is not None else xyz.dtype
            out = xyz.new_empty((new_xyz.shape[0], sum(widths)), dtype=dtype)
        pooled, start = [], 0
        for grouped, mlp, width in zip(makers, self.mlps, widths):
            target = out[:, start:start + width] if out is not None else None
            pooled.append(mlp_rows.run_grouped(mlp, grouped, self.pool_method, out=target))  # (M, width)
            start += width
        return new_xyz, out if out is not None else torch.cat(pooled, dim=1)


class StackPointnetFPModule(nn.Module):
    """Feature propagation between stacked frames: 3-NN inverse-distance interpolation, then a shared MLP."""

    def __init__(self, *, mlp: List[int]):
        super().__init__()
        self.mlp = shared_mlp(mlp)

    def forward(self, unknown: torch.Tensor, unknown_batch_cnt: torch.Tensor, known: torch.Tensor,
                known_batch_cnt: torch.Tensor, unknown_feats: Optional[torch.Tensor] = None,
                known_feats: Optional[torch.Tensor] = None) -> torch.Tensor:
        """unknown (N1+N2.., 3), known (M1+M2.., 3), unknown_feats (N.., C1), known_feats (M.., C2) -> (N.., C_out)."""
        dist, idx = pointnet2_utils.three_nn(unknown, unknown_batch_cnt, known, known_batch_cnt)
        dist_recip = 1.0 / (dist + 1e-8)
        weight = dist_recip / torch.sum(dist_recip, dim=-1, keepdim=True)
        interpolated = pointnet2_utils.three_interpolate(known_feats, idx, weight)  # (N, C2)
        if unknown_feats is not None:
            interpolated = torch.cat([interpolated, unknown_feats], dim=1)  # (N, C2 + C1)
        return mlp_rows.grouped_mlp(self.mlp, lambda g0, g1: interpolated[g0:g1], interpolated.shape[0], 1,
                                    interpolated.shape[1], None)  # (N, C_out)
