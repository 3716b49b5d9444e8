"""`DynamicMeanVFE` (cfg name `DynMeanVFE`): voxelizes the raw points itself, each voxel's feature the mean of
all its points (OpenPCDet's `pcdet/models/backbones_3d/vfe/dynamic_mean_vfe.py`; the scatter-mean is
`pcdet_trail.ops.dynamic_voxel`, pure torch). Used with the data processor
`transform_points_to_voxels_placeholder`, which only sets the grid: no `voxels` reach the model."""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from pcdet_trail.ops.dynamic_voxel import dynamic_voxel_mean

from .vfe_template import VFETemplate


class DynamicMeanVFE(VFETemplate):
    def __init__(self, model_cfg, num_point_features: int, voxel_size: Sequence[float], grid_size: Sequence[int],
                 point_cloud_range: Sequence[float], **kwargs):
        super().__init__(model_cfg=model_cfg)
        if voxel_size is None or grid_size is None:
            raise ValueError("DynMeanVFE needs the dataset's voxel grid: add a `transform_points_to_voxels` or "
                             "`transform_points_to_voxels_placeholder` entry with VOXEL_SIZE to DATA_PROCESSOR")
        self.num_point_features = num_point_features
        self.voxel_size = [float(v) for v in voxel_size]
        self.grid_size = [int(g) for g in np.asarray(grid_size).tolist()]
        self.point_cloud_range = [float(v) for v in np.asarray(point_cloud_range, dtype=np.float32).tolist()]

    def get_output_feature_dim(self) -> int:
        return self.num_point_features

    @torch.no_grad()
    def forward(self, batch_dict: dict, **kwargs) -> dict:
        """
        Args:
            batch_dict: points (N, 1 + C) [batch_idx, x, y, z, ...]
        Returns:
            batch_dict with voxel_features (V, C) (mean of each voxel's points) and voxel_coords (V, 4) int32
            [batch_idx, z, y, x], in ascending (batch, x, y, z) order
        """
        points = batch_dict['points']
        if points.dim() != 2 or points.shape[1] != 1 + self.num_point_features:
            raise ValueError(f"DynMeanVFE: batch_dict['points'] must be (N, 1 + {self.num_point_features}) "
                             f"[batch_idx, x, y, z, ...], got {tuple(points.shape)}")
        features, coords, _ = dynamic_voxel_mean(points, self.point_cloud_range, self.voxel_size, self.grid_size)
        batch_dict['voxel_features'] = features.contiguous()
        batch_dict['voxel_coords'] = coords.contiguous()
        return batch_dict
