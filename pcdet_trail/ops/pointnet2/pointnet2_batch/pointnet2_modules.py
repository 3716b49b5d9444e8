"""PointNet++ set-abstraction and feature-propagation modules on padded batches (PointRCNN's PointNet2MSG).

Constructor signatures and state_dict layout follow OpenPCDet: `mlps.<scale>.<j>` = Conv2d(1x1, no
bias), BatchNorm2d, ReLU repeated, and `mlp.<j>` likewise for PointnetFPModule. (The `bn` flag is
accepted and ignored, as in OpenPCDet, so checkpoints always carry the BN entries.) Unlike
OpenPCDet, the caller's `mlps` lists are not modified.

The MLPs run channels-last (`..shared_mlp`: one row per (frame, centre, sample), `F.linear` with the conv
weights, chunked in eval); `forward` keeps OpenPCDet's (B, C, N) interface and `forward_channels_last`
takes and returns (B, N, C) features, so that a model can stay channels-last from level to level.
"""
from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from .. import shared_mlp as mlp_rows
from . import pointnet2_utils


def shared_mlp(channels: Sequence[int]) -> nn.Sequential:
    """[Conv2d(1x1, no bias), BatchNorm2d, ReLU] for each consecutive pair of `channels`."""
    layers: List[nn.Module] = []
    for c_in, c_out in zip(channels[:-1], channels[1:]):
        layers.extend([nn.Conv2d(c_in, c_out, kernel_size=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU()])
    return nn.Sequential(*layers)


def pool_samples(features: torch.Tensor, pool_method: str) -> torch.Tensor:
    """Pool (B, C, npoint, nsample) over the samples -> (B, C, npoint)."""
    if pool_method == "max_pool":
        return F.max_pool2d(features, kernel_size=[1, features.size(3)]).squeeze(-1)
    if pool_method == "avg_pool":
        return F.avg_pool2d(features, kernel_size=[1, features.size(3)]).squeeze(-1)
    raise ValueError(f"pool_method: expected 'max_pool' or 'avg_pool', got {pool_method!r}")


class _PointnetSAModuleBase(nn.Module):
    def __init__(self):
        super().__init__()
        self.npoint = None
        self.groupers = None
        self.mlps = None
        self.pool_method = "max_pool"

    def forward(self, xyz: torch.Tensor, features: Optional[torch.Tensor] = None,
                new_xyz: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
        """xyz (B, N, 3), features (B, C, N) -> new_xyz (B, npoint, 3), new_features (B, sum_k mlps[k][-1], npoint).

        new_xyz defaults to the furthest-point sample of xyz (None when npoint is None: group all).
        """
        features_cl = features.transpose(1, 2) if features is not None else None  # (B, N, C) view
        new_xyz, new_features = self.forward_channels_last(xyz, features_cl, new_xyz)
        return new_xyz, new_features.transpose(1, 2).contiguous()

    def forward_channels_last(self, xyz: torch.Tensor, features: Optional[torch.Tensor] = None,
                              new_xyz: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
        """`forward` with channels-last features: features (B, N, C) -> new_features (B, npoint, C_out)."""
        if new_xyz is None and self.npoint is not None:
            sample_idx = pointnet2_utils.farthest_point_sample(xyz, self.npoint).long()  # (B, npoint)
            new_xyz = torch.gather(xyz, 1, sample_idx[:, :, None].expand(-1, -1, 3))  # (B, npoint, 3)
        makers = [grouper.row_maker(xyz, new_xyz, features, first_conv=mlp_rows.first_conv(mlp))
                  for grouper, mlp in zip(self.groupers, self.mlps)]
        widths = [mlp_rows.out_width(mlp, maker.channels) for mlp, maker in zip(self.mlps, makers)]
        out = None
        if all(mlp_rows.can_chunk(mlp) for mlp in self.mlps):  # eval: every scale writes into its columns
            out = xyz.new_empty((makers[0].num_groups, sum(widths)), dtype=_feature_dtype(xyz, features))
        pooled, start = [], 0
        for grouped, mlp, width in zip(makers, self.mlps, widths):
            target = out[:, start:start + width] if out is not None else None
            pooled.append(mlp_rows.run_grouped(mlp, grouped, self.pool_method, out=target))  # (B * npoint, width)
            start += width
        new_features = out if out is not None else torch.cat(pooled, dim=1)
        return new_xyz, new_features.view(xyz.shape[0], -1, new_features.shape[1])


def _feature_dtype(xyz: torch.Tensor, features: Optional[torch.Tensor]) -> torch.dtype:
    return torch.promote_types(xyz.dtype, features.dtype) if features is not None else xyz.dtype


class PointnetSAModuleMSG(_PointnetSAModuleBase):
    """PointNet set abstraction with multi-scale grouping."""

    def __init__(self, *, npoint: Optional[int], radii: List[float], nsamples: List[int], mlps: List[List[int]],
                 bn: bool = True, use_xyz: bool = True, pool_method: str = "max_pool"):
        """mlps[k] = [C_in, ..., C_out] of scale k (C_in without xyz; 3 is added when use_xyz)."""
        super().__init__()
        if not len(radii) == len(nsamples) == len(mlps):
            raise ValueError(f"radii, nsamples and mlps need one entry per scale, got "
                             f"{len(radii)}, {len(nsamples)} and {len(mlps)}")
        self.npoint = npoint
        self.groupers = nn.ModuleList()
        self.mlps = nn.ModuleList()
        for radius, nsample, spec in zip(radii, nsamples, mlps):
            self.groupers.append(pointnet2_utils.QueryAndGroup(radius, nsample, use_xyz=use_xyz)
                                 if npoint is not None else pointnet2_utils.GroupAll(use_xyz))
            channels = list(spec)
            if use_xyz:
                channels[0] += 3
            self.mlps.append(shared_mlp(channels))
        self.pool_method = pool_method


class PointnetSAModule(PointnetSAModuleMSG):
    """PointNet set abstraction with a single scale."""

    def __init__(self, *, mlp: List[int], npoint: Optional[int] = None, radius: Optional[float] = None,
                 nsample: Optional[int] = None, bn: bool = True, use_xyz: bool = True,
                 pool_method: str = "max_pool"):
        super().__init__(mlps=[mlp], npoint=npoint, radii=[radius], nsamples=[nsample], bn=bn,
                         use_xyz=use_xyz, pool_method=pool_method)


class PointnetFPModule(nn.Module):
    """Feature propagation: inverse-distance interpolation from 3 known neighbours, then a shared MLP."""

    def __init__(self, *, mlp: List[int], bn: bool = True):
        super().__init__()
        self.mlp = shared_mlp(mlp)

    def forward(self, unknown: torch.Tensor, known: Optional[torch.Tensor], unknow_feats: Optional[torch.Tensor],
                known_feats: torch.Tensor) -> torch.Tensor:
        """unknown (B, n, 3), known (B, m, 3), unknow_feats (B, C1, n), known_feats (B, C2, m) -> (B, mlp[-1], n)."""
        new_features = self.forward_channels_last(
            unknown, known, unknow_feats.transpose(1, 2) if unknow_feats is not None else None,
            known_feats.transpose(1, 2))
        return new_features.transpose(1, 2).contiguous()

    def forward_channels_last(self, unknown: torch.Tensor, known: Optional[torch.Tensor],
                              unknow_feats: Optional[torch.Tensor], known_feats: torch.Tensor) -> torch.Tensor:
        """`forward` channels-last: unknow_feats (B, n, C1), known_feats (B, m, C2) -> (B, n, mlp[-1])."""
        batch, num_unknown = unknown.shape[0], unknown.shape[1]
        skip = unknow_feats.reshape(batch * num_unknown, -1) if unknow_feats is not None else None  # (B n, C1)
        channels = known_feats.shape[2] + (skip.shape[1] if skip is not None else 0)
        conv, layers = mlp_rows.first_conv(self.mlp), self.mlp
        project = conv is not None and mlp_rows.should_project(known_feats.shape[0] * known_feats.shape[1],
                                                               batch * num_unknown, known_feats.shape[2])
        if project:  # conv(interpolation) = interpolation of the conv applied per known point (all linear)
            weight = mlp_rows.linear_weight(conv)  # (C_out, C2 + C1)
            if weight.shape[1] != channels:
                raise ValueError(f"PointnetFPModule: mlp[0] = {weight.shape[1]} channels, the inputs give {channels}")
            c2 = known_feats.shape[2]
            known_feats = F.linear(known_feats, weight[:, :c2], conv.bias)  # (B, m, C_out)
            layers, w_skip = self.mlp[1:], weight[:, c2:]
        interpolate = _interpolation_rows(unknown, known, known_feats)  # (g0, g1) -> (g1 - g0, C2 or C_out)

        def make_rows(g0: int, g1: int) -> torch.Tensor:
            rows = interpolate(g0, g1)
            if skip is None:
                return rows
            if project:  # in place only on the fresh rows of an interpolation
                add = rows.addmm_ if known is not None else rows.addmm
                return add(skip[g0:g1].to(rows.dtype), w_skip.t().to(rows.dtype))
            return torch.cat([rows, skip[g0:g1].to(rows.dtype)], dim=1)
        width = known_feats.shape[2] if project else channels
        new_features = mlp_rows.grouped_mlp(layers, make_rows, batch * num_unknown, 1, width, None,
                                            rows_are_own=skip is not None or known is not None)
        return new_features.view(batch, num_unknown, -1)


def _interpolation_rows(unknown: torch.Tensor, known: Optional[torch.Tensor],
                        known_feats: torch.Tensor) -> mlp_rows.RowMaker:
    """Rows g0..g1-1 (flattened over B, n) of the inverse-distance interpolation of known_feats (B, m, C2)
    at unknown (B, n, 3) from the 3 nearest known points (B, m, 3); known None: known_feats (B, 1, C2) broadcast."""
    batch, num_unknown, channels = unknown.shape[0], unknown.shape[1], known_feats.shape[2]
    if known is None:
        table = known_feats.expand(batch, num_unknown, channels).reshape(-1, channels)
        return lambda g0, g1: table[g0:g1]
    dist, idx = pointnet2_utils.three_nn(unknown, known)  # (B, n, 3)
    dist_recip = 1.0 / (dist + 1e-8)
    weight = (dist_recip / torch.sum(dist_recip, dim=2, keepdim=True)).detach()  # no weight gradient (OpenPCDet)
    weight = weight.to(known_feats.dtype).view(-1, 3, 1)  # (B n, 3, 1)
    offsets = torch.arange(batch, device=known.device) * known.shape[1]
    flat_idx = (idx.long() + offsets[:, None, None]).view(-1, 3)  # (B n, 3) rows of the (B m, C2) table
    table = known_feats.reshape(-1, channels)

    def make_rows(g0: int, g1: int) -> torch.Tensor:
        neighbours = table.index_select(0, flat_idx[g0:g1].reshape(-1)).view(g1 - g0, 3, channels)
        return (neighbours * weight[g0:g1]).sum(dim=1)  # (g1 - g0, C2)
    return make_rows
