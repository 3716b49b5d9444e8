"""`PointNet2MSG` (OpenPCDet's `pcdet/models/backbones_3d/pointnet2_backbone.py`): PointRCNN's point-wise
backbone, multi-scale set abstraction down to `SA_CONFIG.NPOINTS[-1]` points, then feature propagation back
to every input point. Every frame must hold the same number of points (the `sample_points` processor).
Features stay channels-last (B, N, C) from level to level (`forward_channels_last` of the pointnet2 modules);
OpenPCDet's (B, C, N) layout is never built."""
from __future__ import annotations

from typing import List, Optional, Tuple

import torch
import torch.nn as nn

from pcdet_trail.ops.pointnet2.pointnet2_batch import pointnet2_modules


def _check_sa_config(sa_cfg) -> None:
    keys = ('NPOINTS', 'RADIUS', 'NSAMPLE', 'MLPS')
    missing = [k for k in keys if k not in sa_cfg]
    if missing:
        raise KeyError(f"BACKBONE_3D.SA_CONFIG needs {', '.join(missing)}")
    lengths = {k: len(sa_cfg[k]) for k in keys}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"BACKBONE_3D.SA_CONFIG lists need one entry per level, got lengths {lengths}")


class PointNet2MSG(nn.Module):
    """state_dict: `SA_modules.<k>.mlps.<scale>.*` and `FP_modules.<k>.mlp.*`, as in OpenPCDet."""

    def __init__(self, model_cfg, input_channels: int, **kwargs):
        super().__init__()
        self.model_cfg = model_cfg
        sa_cfg = model_cfg.SA_CONFIG
        _check_sa_config(sa_cfg)
        self.SA_modules = nn.ModuleList()
        channel_in = input_channels - 3  # features beyond xyz
        skip_channel_list = [channel_in]
        for k in range(len(sa_cfg.NPOINTS)):
            mlps = [[channel_in] + list(spec) for spec in sa_cfg.MLPS[k]]
            self.SA_modules.append(pointnet2_modules.PointnetSAModuleMSG(
                npoint=sa_cfg.NPOINTS[k], radii=sa_cfg.RADIUS[k], nsamples=sa_cfg.NSAMPLE[k], mlps=mlps,
                use_xyz=sa_cfg.get('USE_XYZ', True)))
            channel_in = sum(spec[-1] for spec in mlps)
            skip_channel_list.append(channel_in)
        fp_mlps = model_cfg.FP_MLPS
        self.FP_modules = nn.ModuleList()
        for k in range(len(fp_mlps)):
            pre_channel = fp_mlps[k + 1][-1] if k + 1 < len(fp_mlps) else channel_in
            self.FP_modules.append(pointnet2_modules.PointnetFPModule(
                mlp=[pre_channel + skip_channel_list[k]] + list(fp_mlps[k])))
        self.num_point_features = fp_mlps[0][-1]

    @staticmethod
    def break_up_pc(pc: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, Optional[torch.Tensor]]:
        """(N, 4 + C) [bs_idx, x, y, z, ...] -> batch_idx (N,), xyz (N, 3), features (N, C) or None."""
        features = pc[:, 4:].contiguous() if pc.size(-1) > 4 else None
        return pc[:, 0], pc[:, 1:4].contiguous(), features

    @staticmethod
    def _check_equal_counts(batch_idx: torch.Tensor, batch_size: int) -> None:
        counts = torch.bincount(batch_idx.long(), minlength=batch_size)
        if counts.numel() != batch_size or int(counts.min()) != int(counts.max()):
            raise ValueError(f"PointNet2MSG needs the same number of points in every frame (DATA_PROCESSOR "
                             f"sample_points), got {counts.tolist()}")

    def forward(self, batch_dict: dict) -> dict:
        """points (N, 4 + C) -> point_features (N, FP_MLPS[0][-1]), point_coords (N, 4) [bs_idx, x, y, z]."""
        batch_size = batch_dict['batch_size']
        batch_idx, xyz, features = self.break_up_pc(batch_dict['points'])
        self._check_equal_counts(batch_idx, batch_size)
        xyz = xyz.view(batch_size, -1, 3)  # (B, n, 3)
        if features is not None:
            features = features.view(batch_size, -1, features.shape[-1])  # (B, n, C)
        l_xyz, l_features = [xyz], [features]
        for sa_module in self.SA_modules:
            li_xyz, li_features = sa_module.forward_channels_last(l_xyz[-1], l_features[-1])  # (B, npoint, C_k)
            l_xyz.append(li_xyz)
            l_features.append(li_features)
        l_features = self._propagate(l_xyz, l_features)
        point_features = l_features[0]  # (B, n, C)
        batch_dict['point_features'] = point_features.reshape(-1, point_features.shape[-1])
        batch_dict['point_coords'] = torch.cat((batch_idx[:, None].float(), l_xyz[0].view(-1, 3)), dim=1)
        return batch_dict

    def _propagate(self, l_xyz: List[torch.Tensor], l_features: List[torch.Tensor]) -> List[torch.Tensor]:
        """Feature propagation from the coarsest level up: level i-1 gets FP(level i-1, level i) (channels-last)."""
        l_features = list(l_features)
        for i in range(-1, -(len(self.FP_modules) + 1), -1):
            l_features[i - 1] = self.FP_modules[i].forward_channels_last(
                l_xyz[i - 1], l_xyz[i], l_features[i - 1], l_features[i])
        return l_features
