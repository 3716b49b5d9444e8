"""`PVRCNNHead`: PV-RCNN's RoI-grid pooling head (the semantics of OpenPCDet's
`pcdet/models/roi_heads/pvrcnn_head.py`).

Each RoI gets GRID_SIZE^3 grid points at the centres of a regular grid over the box (in the box frame,
then rotated by its heading and moved to its centre); each grid point pools the keypoint features
`point_features` weighted by their foreground score `point_cls_scores` with a multi-scale set abstraction
(ROI_GRID_POOL); the flattened grid goes through SHARED_FC, then CLS_FC -> `rcnn_cls` and REG_FC -> `rcnn_reg`.
In eval (no gradients) the FC stacks run as matrix products on (RoI, channel) rows with the Conv1d weights
(`ops.pointnet2.shared_mlp`); training runs the Conv1d modules on (RoI, C, 1), as OpenPCDet, so that dropout
draws and rounding stay OpenPCDet's.
"""
from __future__ import annotations

from typing import Tuple

import torch

from pcdet_trail.ops.pointnet2 import shared_mlp as mlp_rows
from pcdet_trail.ops.pointnet2.pointnet2_stack import pointnet2_modules as stack_modules
from pcdet_trail.utils import common_utils

from .roi_head_template import RoIHeadTemplate, shared_fc_layers


def dense_grid_points(rois: torch.Tensor, grid_size: int) -> torch.Tensor:
    """Grid-cell centres of each RoI (R, 7 + C) in its own frame -> (R, G^3, 3); x slowest, z fastest."""
    steps = (torch.arange(grid_size, device=rois.device, dtype=rois.dtype) + 0.5) / grid_size  # (G,)
    gx, gy, gz = torch.meshgrid(steps, steps, steps, indexing='ij')
    unit = torch.stack([gx, gy, gz], dim=-1).view(1, -1, 3)  # (1, G^3, 3) in (0, 1)
    sizes = rois[:, 3:6].unsqueeze(1)  # (R, 1, 3)
    return unit * sizes - sizes / 2


def global_grid_points(rois: torch.Tensor, grid_size: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """rois (..., 7 + C) -> (global grid points (R, G^3, 3), local grid points (R, G^3, 3))."""
    rois = rois.reshape(-1, rois.shape[-1])
    local = dense_grid_points(rois, grid_size)
    rotated = common_utils.rotate_points_along_z(local.clone(), rois[:, 6])
    return rotated + rois[:, None, 0:3], local


class PVRCNNHead(RoIHeadTemplate):
    """RoI head of PV-RCNN; keys read: rois (or first-stage box preds), point_coords, point_features,
    point_cls_scores; written: rois, roi_labels, batch_cls_preds/batch_box_preds (eval)."""

    def __init__(self, input_channels: int, model_cfg, num_class: int = 1, **kwargs):
        super().__init__(num_class=num_class, model_cfg=model_cfg)
        pool_cfg = model_cfg.ROI_GRID_POOL
        self.roi_grid_pool_layer, num_c_out = stack_modules.build_local_aggregation_module(
            input_channels=input_channels, config=pool_cfg)
        pre_channel = pool_cfg.GRID_SIZE ** 3 * num_c_out
        self.shared_fc_layer, pre_channel = shared_fc_layers(pre_channel, model_cfg.SHARED_FC, model_cfg.DP_RATIO)
        self.cls_layers = self.make_fc_layers(input_channels=pre_channel, output_channels=self.num_class,
                                              fc_list=model_cfg.CLS_FC)
        self.reg_layers = self.make_fc_layers(input_channels=pre_channel,
                                              output_channels=self.box_coder.code_size * self.num_class,
                                              fc_list=model_cfg.REG_FC)
        self.init_weights(weight_init='xavier')

    # ------------------------------------------------------------------------------------------- pooling
    @staticmethod
    def get_dense_grid_points(rois: torch.Tensor, batch_size_rcnn: int, grid_size: int) -> torch.Tensor:
        return dense_grid_points(rois.view(batch_size_rcnn, -1), grid_size)

    def get_global_grid_points_of_roi(self, rois: torch.Tensor, grid_size: int) -> Tuple[torch.Tensor, torch.Tensor]:
        return global_grid_points(rois, grid_size)

    def roi_grid_pool(self, batch_dict: dict) -> torch.Tensor:
        """-> pooled features (B * N_roi, G^3, C) of the score-weighted keypoint features."""
        batch_size = batch_dict['batch_size']
        rois = batch_dict['rois']  # (B, N, 7 + C)
        point_coords = batch_dict['point_coords']  # (BK, 4)
        point_features = batch_dict['point_features'] * batch_dict['point_cls_scores'].view(-1, 1)  # (BK, C)
        grid_size = self.model_cfg.ROI_GRID_POOL.GRID_SIZE
        grid_points, _ = global_grid_points(rois, grid_size)  # (BN, G^3, 3)
        new_xyz = grid_points.view(-1, 3)
        xyz_batch_cnt = torch.bincount(point_coords[:, 0].long(), minlength=batch_size)[:batch_size].int()
        new_xyz_batch_cnt = torch.full((batch_size,), rois.shape[1] * grid_size ** 3, dtype=torch.int32,
                                       device=rois.device)
        _, pooled = self.roi_grid_pool_layer(xyz=point_coords[:, 1:4].contiguous(), xyz_batch_cnt=xyz_batch_cnt,
                                             new_xyz=new_xyz, new_xyz_batch_cnt=new_xyz_batch_cnt,
                                             features=point_features.contiguous())  # (BN G^3, C)
        return pooled.view(-1, grid_size ** 3, pooled.shape[-1])

    def fc_heads(self, pooled: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """pooled (BN, G^3, C) -> flattened channel-major -> SHARED_FC -> (rcnn_cls (BN, K), rcnn_reg (BN, code))."""
        batch_size_rcnn = pooled.shape[0]
        flat = pooled.permute(0, 2, 1).reshape(batch_size_rcnn, -1)  # (BN, C * G^3), channel-major
        stacks = (self.shared_fc_layer, self.cls_layers, self.reg_layers)
        if all(mlp_rows.can_chunk(layers) for layers in stacks):  # eval: rows through the Conv1d weights
            shared = mlp_rows.apply_layers(self.shared_fc_layer, flat)  # (BN, 256)
            return mlp_rows.apply_layers(self.cls_layers, shared), mlp_rows.apply_layers(self.reg_layers, shared)
        shared = self.shared_fc_layer(flat[:, :, None])  # (BN, 256, 1)
        rcnn_cls = self.cls_layers(shared).transpose(1, 2).contiguous().squeeze(dim=1)  # (BN, 1 or K)
        rcnn_reg = self.reg_layers(shared).transpose(1, 2).contiguous().squeeze(dim=1)  # (BN, code)
        return rcnn_cls, rcnn_reg

    # ------------------------------------------------------------------------------------------- forward
    def forward(self, batch_dict: dict) -> dict:
        nms_config = self.model_cfg.NMS_CONFIG['TRAIN' if self.training else 'TEST']
        self.proposal_layer(batch_dict, nms_config=nms_config)
        targets_dict = None
        if self.training:
            targets_dict = batch_dict.get('roi_targets_dict', None)
            if targets_dict is None:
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
