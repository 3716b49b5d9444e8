"""`VoxelRCNNHead`: Voxel R-CNN's voxel RoI pooling head (the semantics of OpenPCDet's
`pcdet/models/roi_heads/voxelrcnn_head.py`).

Each RoI gets GRID_SIZE^3 grid points (the PV-RCNN grid, `pvrcnn_head.global_grid_points`); for every
source `x_conv2..x_conv4` of ROI_GRID_POOL.FEATURES_SOURCE the grid points' voxel cells at that stride
query the neighbouring non-empty voxels of the sparse tensor (`NeighborVoxelSAModuleMSG`, a dense voxel ->
row table of the tensor), the pooled scales are concatenated per grid point, flattened grid-point-major and
go through SHARED_FC (Linear + BN1d + ReLU, Dropout between), then CLS_FC -> `cls_pred_layer` and REG_FC ->
`reg_pred_layer`.

As in OpenPCDet, the REG_FC stack is built with the width after CLS_FC as its input (both stacks read the
shared features), so CLS_FC must end at SHARED_FC's width; another cfg is refused at build time.
"""
from __future__ import annotations

from typing import List, Sequence, Tuple

import torch
import torch.nn as nn

from pcdet_trail.ops.pointnet2.pointnet2_stack import voxel_pool_modules
from pcdet_trail.utils import common_utils
from pcdet_trail.utils.errors import ConfigError

from .pvrcnn_head import dense_grid_points, global_grid_points
from .roi_head_template import RoIHeadTemplate


def fc_stack(pre_channel: int, widths: Sequence[int], dp_ratio: float, inplace_relu: bool = False
             ) -> Tuple[nn.Sequential, int]:
    """[Linear(no bias) -> BN1d -> ReLU] per width with Dropout between them when DP_RATIO > 0 -> (stack, width)."""
    layers: List[nn.Module] = []
    for k, width in enumerate(widths):
        layers += [nn.Linear(pre_channel, width, bias=False), nn.BatchNorm1d(width), nn.ReLU(inplace=inplace_relu)]
        pre_channel = width
        if k != len(widths) - 1 and dp_ratio > 0:
            layers.append(nn.Dropout(dp_ratio))
    return nn.Sequential(*layers), pre_channel


def grid_voxel_coords(grid_xyz: torch.Tensor, point_cloud_range, voxel_size) -> torch.Tensor:
    """grid_xyz (B, P, 3) -> (B, P, 3) float voxel cells [x, y, z] at stride 1 (floor division, as OpenPCDet)."""
    axes = [(grid_xyz[:, :, a:a + 1] - float(point_cloud_range[a])) // float(voxel_size[a]) for a in range(3)]
    return torch.cat(axes, dim=-1)


class VoxelRCNNHead(RoIHeadTemplate):
    """RoI head of Voxel R-CNN; keys read: rois (or first-stage box preds), multi_scale_3d_features,
    multi_scale_3d_strides; written: rois, roi_labels, batch_cls_preds/batch_box_preds (eval)."""

    def __init__(self, backbone_channels: dict, model_cfg, point_cloud_range, voxel_size, num_class: int = 1,
                 **kwargs):
        super().__init__(num_class=num_class, model_cfg=model_cfg)
        self.pool_cfg = model_cfg.ROI_GRID_POOL
        self.point_cloud_range = point_cloud_range
        self.voxel_size = voxel_size
        self.roi_grid_pool_layers, c_out = self._pool_layers(backbone_channels)
        pre_channel = self.pool_cfg.GRID_SIZE ** 3 * c_out
        self.shared_fc_layer, shared_width = fc_stack(pre_channel, model_cfg.SHARED_FC, model_cfg.DP_RATIO,
                                                      inplace_relu=True)
        self.cls_fc_layers, cls_width = fc_stack(shared_width, model_cfg.CLS_FC, model_cfg.DP_RATIO)
        self.cls_pred_layer = nn.Linear(cls_width, self.num_class, bias=True)
        if cls_width != shared_width:
            raise ConfigError(f"ROI_HEAD ({model_cfg.NAME}): CLS_FC must end at SHARED_FC's width ({shared_width}), "
                              f"got {cls_width}: OpenPCDet builds REG_FC on the width after CLS_FC")
        self.reg_fc_layers, reg_width = fc_stack(cls_width, model_cfg.REG_FC, model_cfg.DP_RATIO)
        self.reg_pred_layer = nn.Linear(reg_width, self.box_coder.code_size * self.num_class, bias=True)
        self.init_weights()

    def _pool_layers(self, backbone_channels: dict) -> Tuple[nn.ModuleList, int]:
        """One NeighborVoxelSAModuleMSG per FEATURES_SOURCE (each MLP gets the source's channels prepended)."""
        if not backbone_channels:
            raise ConfigError(f"ROI_HEAD ({self.model_cfg.NAME}) needs a BACKBONE_3D that reports its channels "
                              f"(backbone_channels), such as VoxelBackBone8x")
        layers, c_out = nn.ModuleList(), 0
        for src_name in self.pool_cfg.FEATURES_SOURCE:
            if src_name not in backbone_channels:
                raise ConfigError(f"ROI_HEAD.ROI_GRID_POOL.FEATURES_SOURCE: {src_name!r} is not a backbone output "
                                  f"({', '.join(backbone_channels)})")
            layer_cfg = self.pool_cfg.POOL_LAYERS[src_name]
            mlps = [[backbone_channels[src_name]] + list(spec) for spec in layer_cfg.MLPS]
            layers.append(voxel_pool_modules.NeighborVoxelSAModuleMSG(
                query_ranges=layer_cfg.QUERY_RANGES, nsamples=layer_cfg.NSAMPLE, radii=layer_cfg.POOL_RADIUS,
                mlps=mlps, pool_method=layer_cfg.POOL_METHOD))
            c_out += sum(spec[-1] for spec in mlps)
        return layers, c_out

    def init_weights(self) -> None:
        """Xavier-normal FC weights, zero biases; cls_pred N(0, 0.01), reg_pred N(0, 0.001) (the pooling layers
        keep their own kaiming init)."""
        for stack in (self.shared_fc_layer, self.cls_fc_layers, self.reg_fc_layers):
            for m in stack.modules():
                if isinstance(m, nn.Linear):
                    nn.init.xavier_normal_(m.weight)
                    if m.bias is not None:
                        nn.init.constant_(m.bias, 0)
        nn.init.normal_(self.cls_pred_layer.weight, 0, 0.01)
        nn.init.constant_(self.cls_pred_layer.bias, 0)
        nn.init.normal_(self.reg_pred_layer.weight, mean=0, std=0.001)
        nn.init.constant_(self.reg_pred_layer.bias, 0)

    # ------------------------------------------------------------------------------------------- pooling
    @staticmethod
    def get_dense_grid_points(rois: torch.Tensor, batch_size_rcnn: int, grid_size: int) -> torch.Tensor:
        return dense_grid_points(rois.view(batch_size_rcnn, -1), grid_size)

    def get_global_grid_points_of_roi(self, rois: torch.Tensor, grid_size: int) -> Tuple[torch.Tensor, torch.Tensor]:
        return global_grid_points(rois, grid_size)

    def _pool_source(self, k: int, src_name: str, batch_dict: dict, grid_xyz: torch.Tensor,
                     grid_cells: torch.Tensor, grid_batch_cnt: torch.Tensor) -> torch.Tensor:
        """Source k: grid points (B, P, 3) with stride-1 cells (B, P, 3) -> pooled (B * P, C_k)."""
        batch_size = batch_dict['batch_size']
        stride = batch_dict['multi_scale_3d_strides'][src_name]
        key = 'multi_scale_3d_features_post' if batch_dict.get('with_voxel_feature_transform', False) else \
            'multi_scale_3d_features'
        sp_tensor = batch_dict[key][src_name]
        coords = sp_tensor.indices  # (N, 4) [b, z, y, x]
        voxel_xyz = common_utils.get_voxel_centers(coords[:, 1:4], downsample_times=stride,
                                                   voxel_size=self.voxel_size, point_cloud_range=self.point_cloud_range)
        voxel_batch_cnt = torch.bincount(coords[:, 0].long(), minlength=batch_size)[:batch_size].int()
        voxel2point = common_utils.generate_voxel2pinds(sp_tensor)  # (B, Z, Y, X)
        batch_idx = torch.arange(batch_size, device=grid_xyz.device, dtype=grid_xyz.dtype)
        batch_idx = batch_idx.view(-1, 1, 1).expand(-1, grid_xyz.shape[1], 1)
        new_coords = torch.cat([batch_idx, grid_cells // stride], dim=-1).int()  # (B, P, 4) [b, x, y, z]
        return self.roi_grid_pool_layers[k](
            xyz=voxel_xyz.contiguous(), xyz_batch_cnt=voxel_batch_cnt, new_xyz=grid_xyz.reshape(-1, 3),
            new_xyz_batch_cnt=grid_batch_cnt, new_coords=new_coords.view(-1, 4),
            features=sp_tensor.features.contiguous(), voxel2point_indices=voxel2point)

    def roi_grid_pool(self, batch_dict: dict) -> torch.Tensor:
        """-> pooled features (B * N_roi, G^3, sum of the sources' channels)."""
        rois = batch_dict['rois']  # (B, N, 7 + C)
        batch_size = batch_dict['batch_size']
        grid_size = self.pool_cfg.GRID_SIZE
        grid_xyz, _ = global_grid_points(rois, grid_size)  # (BN, G^3, 3)
        grid_xyz = grid_xyz.view(batch_size, -1, 3)  # (B, N G^3, 3)
        grid_cells = grid_voxel_coords(grid_xyz, self.point_cloud_range, self.voxel_size)
        grid_batch_cnt = torch.full((batch_size,), grid_xyz.shape[1], dtype=torch.int32, device=rois.device)
        pooled = []
        for k, src_name in enumerate(self.pool_cfg.FEATURES_SOURCE):
            features = self._pool_source(k, src_name, batch_dict, grid_xyz, grid_cells, grid_batch_cnt)
            pooled.append(features.view(-1, grid_size ** 3, features.shape[-1]))  # (BN, G^3, C_k)
        return torch.cat(pooled, dim=-1)  # (BN, G^3, C)

    def fc_heads(self, pooled: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """pooled (BN, G^3, C) -> flattened grid-point-major -> (rcnn_cls (BN, K), rcnn_reg (BN, code))."""
        shared = self.shared_fc_layer(pooled.reshape(pooled.shape[0], -1))  # (BN, SHARED_FC[-1])
        rcnn_cls = self.cls_pred_layer(self.cls_fc_layers(shared))
        rcnn_reg = self.reg_pred_layer(self.reg_fc_layers(shared))
        return rcnn_cls, rcnn_reg

    # ------------------------------------------------------------------------------------------- forward
    def forward(self, batch_dict: dict) -> dict:
        nms_config = self.model_cfg.NMS_CONFIG['TRAIN' if self.training else 'TEST']
        self.proposal_layer(batch_dict, nms_config=nms_config)
        targets_dict = None
        if self.training:
            targets_dict = self.assign_targets(batch_dict)
            batch_dict['rois'] = targets_dict['rois']
            batch_dict['roi_labels'] = targets_dict['roi_labels']

        pooled = self.roi_grid_pool(batch_dict)  # (BN, G^3, C)
        rcnn_cls, rcnn_reg = self.fc_heads(pooled)  # (BN, 1 or K), (BN, code)

        if self.training:
            targets_dict['rcnn_cls'] = rcnn_cls
            targets_dict['rcnn_reg'] = rcnn_reg
            self.forward_ret_dict = targets_dict
        else:
            batch_cls_preds, batch_box_preds = self.generate_predicted_boxes(
                batch_size=batch_dict['batch_size'], rois=batch_dict['rois'], cls_preds=rcnn_cls, box_preds=rcnn_reg)
            batch_dict['batch_cls_preds'] = batch_cls_preds
            batch_dict['batch_box_preds'] = batch_box_preds
            batch_dict['cls_preds_normalized'] = False
        return batch_dict
