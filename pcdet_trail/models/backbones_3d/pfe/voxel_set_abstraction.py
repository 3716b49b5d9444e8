"""`VoxelSetAbstraction`: PV-RCNN's voxel-to-keypoint encoding (the semantics of OpenPCDet's
`pcdet/models/backbones_3d/pfe/voxel_set_abstraction.py`).

NUM_KEYPOINTS keypoints per frame are drawn by farthest point sampling from the raw points (or the voxel
centres); each keypoint then gathers
  * 'bev': the BEV map `spatial_features` bilinearly interpolated at its (x, y),
  * 'x_conv1'..'x_conv4': multi-scale set abstraction (`StackSAModuleMSG`) of the sparse voxels of that
    stage of the 3D backbone (voxel centres at DOWNSAMPLE_FACTOR x the voxel size),
  * 'raw_points': the same over the raw points and their extra features,
concatenated (`point_features_before_fusion`) and fused by Linear -> BN -> ReLU (`point_features`).
"""
from __future__ import annotations

from typing import List, Optional, Tuple

import torch
import torch.nn as nn

from pcdet_trail.ops.pointnet2.pointnet2_stack import pointnet2_modules as stack_modules
from pcdet_trail.ops.pointnet2.pointnet2_stack import pointnet2_utils as stack_utils
from pcdet_trail.utils import common_utils

GRID_SOURCES = ('bev', 'raw_points')


def bilinear_interpolate_torch(im: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Bilinear sample of im (H, W, C) at continuous pixel coordinates x, y (N,) -> (N, C).

    The four neighbours are clamped to the image and the weights are taken from the clamped corners
    (OpenPCDet's rule: outside the map the weights shrink instead of extrapolating)."""
    height, width = im.shape[0], im.shape[1]
    x0f, y0f = torch.floor(x), torch.floor(y)
    x0 = x0f.long().clamp(0, width - 1)
    x1 = (x0f.long() + 1).clamp(0, width - 1)
    y0 = y0f.long().clamp(0, height - 1)
    y1 = (y0f.long() + 1).clamp(0, height - 1)
    wx0, wx1 = x1.type_as(x) - x, x - x0.type_as(x)  # weight of column x0 and of column x1
    wy0, wy1 = y1.type_as(y) - y, y - y0.type_as(y)
    return (im[y0, x0] * (wx0 * wy0)[:, None] + im[y1, x0] * (wx0 * wy1)[:, None]
            + im[y0, x1] * (wx1 * wy0)[:, None] + im[y1, x1] * (wx1 * wy1)[:, None])


def batch_counts(batch_idx: torch.Tensor, batch_size: int) -> torch.Tensor:
    """(N,) frame index of each stacked row -> (B,) int32 rows per frame."""
    return torch.bincount(batch_idx.long(), minlength=batch_size)[:batch_size].int()


class VoxelSetAbstraction(nn.Module):
    """PFE of PV-RCNN; adds point_features (BK, NUM_OUTPUT_FEATURES), point_features_before_fusion
    (BK, C_in) and point_coords (BK, 4) [bs_idx, x, y, z] to the batch_dict."""

    def __init__(self, model_cfg, voxel_size, point_cloud_range, num_bev_features: Optional[int] = None,
                 num_rawpoint_features: Optional[int] = None, **kwargs):
        super().__init__()
        self.model_cfg = model_cfg
        self.voxel_size = voxel_size
        self.point_cloud_range = point_cloud_range
        self._check_cfg(model_cfg)
        sa_cfg = model_cfg.SA_LAYER

        self.SA_layers = nn.ModuleList()
        self.SA_layer_names: List[str] = []
        self.downsample_times_map = {}
        c_in = 0
        for src_name in model_cfg.FEATURES_SOURCE:
            if src_name in GRID_SOURCES:
                continue
            layer_cfg = sa_cfg[src_name]
            self.downsample_times_map[src_name] = layer_cfg.DOWNSAMPLE_FACTOR
            layer, c_out = stack_modules.build_local_aggregation_module(
                input_channels=self._sa_input_channels(layer_cfg), config=layer_cfg)
            self.SA_layers.append(layer)
            self.SA_layer_names.append(src_name)
            c_in += c_out
        if 'bev' in model_cfg.FEATURES_SOURCE:
            if num_bev_features is None:
                raise ValueError("PFE.FEATURES_SOURCE has 'bev' but the model has no MAP_TO_BEV (num_bev_features)")
            c_in += num_bev_features
        if 'raw_points' in model_cfg.FEATURES_SOURCE:
            self.SA_rawpoints, c_out = stack_modules.build_local_aggregation_module(
                input_channels=num_rawpoint_features - 3, config=sa_cfg['raw_points'])
            c_in += c_out

        self.vsa_point_feature_fusion = nn.Sequential(
            nn.Linear(c_in, model_cfg.NUM_OUTPUT_FEATURES, bias=False),
            nn.BatchNorm1d(model_cfg.NUM_OUTPUT_FEATURES),
            nn.ReLU(),
        )
        self.num_point_features = model_cfg.NUM_OUTPUT_FEATURES
        self.num_point_features_before_fusion = c_in

    @staticmethod
    def _check_cfg(model_cfg) -> None:
        if model_cfg.POINT_SOURCE not in ('raw_points', 'voxel_centers'):
            raise ValueError(f"PFE.POINT_SOURCE must be 'raw_points' or 'voxel_centers', got {model_cfg.POINT_SOURCE!r}")
        if model_cfg.SAMPLE_METHOD != 'FPS':
            raise ValueError(f"PFE.SAMPLE_METHOD: only 'FPS' is available, got {model_cfg.SAMPLE_METHOD!r}")
        for src_name in model_cfg.FEATURES_SOURCE:
            if src_name != 'bev' and src_name not in model_cfg.SA_LAYER:
                raise KeyError(f"PFE.FEATURES_SOURCE has '{src_name}' but PFE.SA_LAYER.{src_name} is missing")
            if src_name != 'bev' and model_cfg.SA_LAYER[src_name].get('FILTER_NEIGHBOR_WITH_ROI', False):
                raise ValueError(f"PFE.SA_LAYER.{src_name}.FILTER_NEIGHBOR_WITH_ROI (PV-RCNN++) is not supported")

    @staticmethod
    def _sa_input_channels(layer_cfg) -> int:
        """INPUT_CHANNELS, else the first width of the first MLP (OpenPCDet's convention)."""
        if layer_cfg.get('INPUT_CHANNELS', None) is not None:
            return layer_cfg.INPUT_CHANNELS
        first = layer_cfg.MLPS[0]
        return first[0] if isinstance(first, (list, tuple)) else first

    # ------------------------------------------------------------------------------------------ keypoints
    def _source_points(self, batch_dict: dict) -> Tuple[torch.Tensor, torch.Tensor]:
        """(xyz (N, 3), frame index (N,)) of the points keypoints are drawn from."""
        if self.model_cfg.POINT_SOURCE == 'raw_points':
            return batch_dict['points'][:, 1:4], batch_dict['points'][:, 0].long()
        coords = batch_dict['voxel_coords']
        centers = common_utils.get_voxel_centers(coords[:, 1:4], downsample_times=1, voxel_size=self.voxel_size,
                                                 point_cloud_range=self.point_cloud_range)
        return centers, coords[:, 0].long()

    def get_sampled_points(self, batch_dict: dict) -> torch.Tensor:
        """FPS keypoints -> (B * NUM_KEYPOINTS, 4) [bs_idx, x, y, z]; a frame with fewer points than
        keypoints repeats its points in FPS order."""
        num_keypoints = self.model_cfg.NUM_KEYPOINTS
        src_points, batch_indices = self._source_points(batch_dict)
        keypoints_list = []
        for bs_idx in range(batch_dict['batch_size']):
            frame = src_points[batch_indices == bs_idx]  # (N, 3)
            if frame.shape[0] == 0:
                raise ValueError(f"VoxelSetAbstraction: frame {bs_idx} has no {self.model_cfg.POINT_SOURCE} "
                                 f"to sample keypoints from")
            idx = stack_utils.farthest_point_sample(frame.unsqueeze(0).contiguous(), num_keypoints)[0].long()
            if frame.shape[0] < num_keypoints:
                times = num_keypoints // frame.shape[0] + 1
                idx = idx[:frame.shape[0]].repeat(times)[:num_keypoints]
            kp = frame[idx]  # (K, 3)
            keypoints_list.append(torch.cat([kp.new_full((num_keypoints, 1), float(bs_idx)), kp], dim=1))
        return torch.cat(keypoints_list, dim=0)

    # ------------------------------------------------------------------------------------------- features
    def interpolate_from_bev_features(self, keypoints: torch.Tensor, bev_features: torch.Tensor,
                                      batch_size: int, bev_stride: int) -> torch.Tensor:
        """keypoints (BK, 4), bev_features (B, C, H, W) -> (BK, C)."""
        x_idxs = (keypoints[:, 1] - self.point_cloud_range[0]) / self.voxel_size[0] / bev_stride
        y_idxs = (keypoints[:, 2] - self.point_cloud_range[1]) / self.voxel_size[1] / bev_stride
        out = []
        for k in range(batch_size):
            mask = keypoints[:, 0] == k
            out.append(bilinear_interpolate_torch(bev_features[k].permute(1, 2, 0), x_idxs[mask], y_idxs[mask]))
        return torch.cat(out, dim=0)

    @staticmethod
    def aggregate_keypoint_features_from_one_source(batch_size: int, aggregate_func: nn.Module, xyz: torch.Tensor,
                                                    xyz_features: Optional[torch.Tensor], xyz_bs_idxs: torch.Tensor,
                                                    new_xyz: torch.Tensor, new_xyz_batch_cnt: torch.Tensor,
                                                    **kwargs) -> torch.Tensor:
        """Set abstraction of stacked points xyz (N, 3) with features (N, C) around new_xyz (M, 3) -> (M, C')."""
        _, pooled = aggregate_func(xyz=xyz.contiguous(), xyz_batch_cnt=batch_counts(xyz_bs_idxs, batch_size),
                                   new_xyz=new_xyz, new_xyz_batch_cnt=new_xyz_batch_cnt,
                                   features=xyz_features.contiguous() if xyz_features is not None else None)
        return pooled

    def forward(self, batch_dict: dict) -> dict:
        batch_size = batch_dict['batch_size']
        keypoints = self.get_sampled_points(batch_dict)  # (BK, 4)
        new_xyz = keypoints[:, 1:4].contiguous()
        new_xyz_batch_cnt = batch_counts(keypoints[:, 0], batch_size)

        features = []
        if 'bev' in self.model_cfg.FEATURES_SOURCE:
            features.append(self.interpolate_from_bev_features(
                keypoints, batch_dict['spatial_features'], batch_size, bev_stride=batch_dict['spatial_features_stride']))
        if 'raw_points' in self.model_cfg.FEATURES_SOURCE:
            raw = batch_dict['points']  # (N, 1 + 3 + C)
            features.append(self.aggregate_keypoint_features_from_one_source(
                batch_size, self.SA_rawpoints, xyz=raw[:, 1:4],
                xyz_features=raw[:, 4:] if raw.shape[1] > 4 else None, xyz_bs_idxs=raw[:, 0],
                new_xyz=new_xyz, new_xyz_batch_cnt=new_xyz_batch_cnt))
        for layer, src_name in zip(self.SA_layers, self.SA_layer_names):
            sparse = batch_dict['multi_scale_3d_features'][src_name]
            coords = sparse.indices  # (V, 4) [bs_idx, z, y, x]
            xyz = common_utils.get_voxel_centers(coords[:, 1:4], downsample_times=self.downsample_times_map[src_name],
                                                 voxel_size=self.voxel_size, point_cloud_range=self.point_cloud_range)
            features.append(self.aggregate_keypoint_features_from_one_source(
                batch_size, layer, xyz=xyz, xyz_features=sparse.features, xyz_bs_idxs=coords[:, 0],
                new_xyz=new_xyz, new_xyz_batch_cnt=new_xyz_batch_cnt))

        point_features = torch.cat(features, dim=-1)  # (BK, C_in)
        batch_dict['point_features_before_fusion'] = point_features
        batch_dict['point_features'] = self.vsa_point_feature_fusion(point_features)  # (BK, C_out)
        batch_dict['point_coords'] = keypoints
        return batch_dict
