"""PointNet++ set-abstraction and feature-propagation modules on padded batches (PointRCNN's PointNet2MSG).

Constructor signatures and state_dict layout follow OpenPCDet: `mlps.<scale>.<j>` = Conv2d(1x1, no
bias), BatchNorm2d, ReLU repeated, and `mlp.<j>` likewise for PointnetFPModule. (The `bn` flag is
accepted and ignored, as in OpenPCDet, so checkpoints always carry the BN entries.) Unlike
OpenPCDet, the caller's `mlps` lists are not modified.
"""
from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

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
        if new_xyz is None and self.npoint is not None:
            sample_idx = pointnet2_utils.farthest_point_sample(xyz, self.npoint)  # (B, npoint)
            new_xyz = pointnet2_utils.gather_operation(xyz.transpose(1, 2).contiguous(), sample_idx)
            new_xyz = new_xyz.transpose(1, 2).contiguous()
        pooled = []
        for grouper, mlp in zip(self.groupers, self.mlps):
            grouped = grouper(xyz, new_xyz, features)  # (B, C_in, npoint, nsample)
            pooled.append(pool_samples(mlp(grouped), self.pool_method))  # (B, C_out, npoint)
        return new_xyz, torch.cat(pooled, dim=1)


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
        if known is not None:
            dist, idx = pointnet2_utils.three_nn(unknown, known)  # (B, n, 3)
            dist_recip = 1.0 / (dist + 1e-8)
            weight = dist_recip / torch.sum(dist_recip, dim=2, keepdim=True)
            interpolated = pointnet2_utils.three_interpolate(known_feats, idx, weight)  # (B, C2, n)
        else:
            interpolated = known_feats.expand(*known_feats.size()[0:2], unknown.size(1))
        if unknow_feats is not None:
            interpolated = torch.cat([interpolated, unknow_feats], dim=1)  # (B, C2 + C1, n)
        return self.mlp(interpolated.unsqueeze(-1)).squeeze(-1)
