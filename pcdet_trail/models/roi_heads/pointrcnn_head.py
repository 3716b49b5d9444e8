"""`PointRCNNHead` (OpenPCDet's `pcdet/models/roi_heads/pointrcnn_head.py`): PointRCNN's second stage.

Each RoI pools up to `ROI_POINT_POOL.NUM_SAMPLED_POINTS` of the first-stage points inside it
(`RoIPointPool3d`), moves them into the RoI's canonical frame (centre at the origin, heading along +x),
lifts [xyz, point score, depth] to the point-feature width, merges both, and runs a small PointNet++
(`SA_CONFIG`) down to one vector per RoI, from which `CLS_FC` / `REG_FC` predict a score and a residual.
As in OpenPCDet, pooling runs without gradient: the second stage does not train the backbone.
The point net runs channels-last on the pooled (RoI, point, channel) rows (`ops.pointnet2.shared_mlp`), with
the same modules and parameters as OpenPCDet's Conv2d layers.
"""
from __future__ import annotations

from typing import List

import torch
import torch.nn as nn

from pcdet_trail.ops.pointnet2 import shared_mlp as mlp_rows
from pcdet_trail.ops.pointnet2.pointnet2_batch import pointnet2_modules
from pcdet_trail.ops.roipoint_pool3d import roipoint_pool3d_utils
from pcdet_trail.utils import common_utils
from .roi_head_template import RoIHeadTemplate

NUM_PREFIX_CHANNELS = 3 + 2  # canonical xyz + point score + point depth


def conv_relu_stack(channels: List[int], use_bn: bool) -> nn.Sequential:
    """[Conv2d(1x1) (+ BN) + ReLU] per consecutive pair of `channels`; the conv has a bias without BN."""
    layers = []
    for c_in, c_out in zip(channels[:-1], channels[1:]):
        layers.append(nn.Conv2d(c_in, c_out, kernel_size=1, bias=not use_bn))
        if use_bn:
            layers.append(nn.BatchNorm2d(c_out))
        layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def canonical_transform(pooled: torch.Tensor, empty_flag: torch.Tensor, rois: torch.Tensor) -> torch.Tensor:
    """pooled (B, M, S, 3 + C) LiDAR-frame points, empty_flag (B, M), rois (B, M, 7+)
    -> (B * M, S, 3 + C) with xyz in each RoI's frame and the rows of empty RoIs zeroed.
    Works in place on `pooled` (a fresh tensor from the pooling layer) and returns a view of it."""
    sampled = pooled.shape[2]
    pooled[..., 0:3] -= rois[:, :, None, 0:3]
    out = pooled.view(-1, sampled, pooled.shape[-1])
    out[:, :, 0:3] = common_utils.rotate_points_along_z(out[:, :, 0:3], -rois.reshape(-1, rois.shape[-1])[:, 6])
    out[empty_flag.view(-1) > 0] = 0
    return out


class PointRCNNHead(RoIHeadTemplate):
    def __init__(self, input_channels: int, model_cfg, num_class: int = 1, **kwargs):
        super().__init__(num_class=num_class, model_cfg=model_cfg)
        self.model_cfg = model_cfg
        use_bn = model_cfg.USE_BN
        self.SA_modules = nn.ModuleList()  # registered first, as in OpenPCDet (state_dict order)
        self.num_prefix_channels = NUM_PREFIX_CHANNELS
        self.xyz_up_layer = conv_relu_stack([NUM_PREFIX_CHANNELS] + list(model_cfg.XYZ_UP_LAYER), use_bn)
        c_out = model_cfg.XYZ_UP_LAYER[-1]
        if c_out != input_channels:
            raise ValueError(f"ROI_HEAD.XYZ_UP_LAYER[-1] ({c_out}) must equal the point feature width "
                             f"({input_channels}, BACKBONE_3D.FP_MLPS[0][-1]): both halves are merged channel-wise")
        self.merge_down_layer = conv_relu_stack([c_out * 2, c_out], use_bn)
        channel_in = self._build_sa_modules(input_channels, use_bn)
        self.cls_layers = self.make_fc_layers(input_channels=channel_in, output_channels=self.num_class,
                                              fc_list=model_cfg.CLS_FC)
        self.reg_layers = self.make_fc_layers(input_channels=channel_in,
                                              output_channels=self.box_coder.code_size * self.num_class,
                                              fc_list=model_cfg.REG_FC)
        pool_cfg = model_cfg.ROI_POINT_POOL
        self.roipoint_pool3d_layer = roipoint_pool3d_utils.RoIPointPool3d(
            num_sampled_points=pool_cfg.NUM_SAMPLED_POINTS, pool_extra_width=pool_cfg.POOL_EXTRA_WIDTH)
        self.init_weights(weight_init='xavier')

    def _build_sa_modules(self, channel_in: int, use_bn: bool) -> int:
        """Single-scale SA levels from `SA_CONFIG` (NPOINTS -1: group all); returns the output width."""
        sa_cfg = self.model_cfg.SA_CONFIG
        for k in range(len(sa_cfg.NPOINTS)):
            mlps = [channel_in] + list(sa_cfg.MLPS[k])
            npoint = sa_cfg.NPOINTS[k] if sa_cfg.NPOINTS[k] != -1 else None
            self.SA_modules.append(pointnet2_modules.PointnetSAModule(
                npoint=npoint, radius=sa_cfg.RADIUS[k], nsample=sa_cfg.NSAMPLE[k], mlp=mlps, use_xyz=True,
                bn=use_bn))
            channel_in = mlps[-1]
        return channel_in

    def roipool3d_gpu(self, batch_dict: dict) -> torch.Tensor:
        """rois (B, M, 7), point_coords (N, 4), point_features (N, C), point_cls_scores (N,)
        -> pooled features (B * M, NUM_SAMPLED_POINTS, 5 + C) in the RoI frames (runs on any device)."""
        batch_size = batch_dict['batch_size']
        point_coords = batch_dict['point_coords'][:, 1:4]  # (N, 3)
        counts = torch.bincount(batch_dict['point_coords'][:, 0].long(), minlength=batch_size)
        if int(counts.min()) != int(counts.max()):
            raise ValueError(f"PointRCNNHead needs the same number of points per frame, got {counts.tolist()}")
        rois = batch_dict['rois']  # (B, M, 7)
        point_scores = batch_dict['point_cls_scores'].detach()  # (N,)
        point_depths = point_coords.norm(dim=1) / self.model_cfg.ROI_POINT_POOL.DEPTH_NORMALIZER - 0.5
        features = torch.cat([point_scores[:, None], point_depths[:, None], batch_dict['point_features']], dim=1)
        with torch.no_grad():
            pooled, empty_flag = self.roipoint_pool3d_layer(
                point_coords.view(batch_size, -1, 3), features.view(batch_size, -1, features.shape[-1]), rois
            )  # (B, M, S, 3 + 2 + C), (B, M)
            return canonical_transform(pooled, empty_flag, rois)

    def forward(self, batch_dict: dict) -> dict:
        """Proposals (NMS of the point boxes) -> [training: sampled RoIs + targets] -> pooled points ->
        rcnn_cls (B * M, 1), rcnn_reg (B * M, 7); in eval batch_cls_preds / batch_box_preds (B, M, .)."""
        targets_dict = self.proposal_layer(
            batch_dict, nms_config=self.model_cfg.NMS_CONFIG['TRAIN' if self.training else 'TEST'])
        if self.training:
            targets_dict = self.assign_targets(batch_dict)
            batch_dict['rois'] = targets_dict['rois']
            batch_dict['roi_labels'] = targets_dict['roi_labels']
        pooled = self.roipool3d_gpu(batch_dict)  # (BM, S, 5 + C)
        shared_features = self._point_net(pooled)  # (BM, C', 1)
        rcnn_cls = self.cls_layers(shared_features).transpose(1, 2).contiguous().squeeze(dim=1)  # (BM, 1)
        rcnn_reg = self.reg_layers(shared_features).transpose(1, 2).contiguous().squeeze(dim=1)  # (BM, 7)
        if not self.training:
            batch_cls_preds, batch_box_preds = self.generate_predicted_boxes(
                batch_size=batch_dict['batch_size'], rois=batch_dict['rois'], cls_preds=rcnn_cls, box_preds=rcnn_reg)
            batch_dict['batch_cls_preds'] = batch_cls_preds
            batch_dict['batch_box_preds'] = batch_box_preds
            batch_dict['cls_preds_normalized'] = False
        else:
            targets_dict['rcnn_cls'] = rcnn_cls
            targets_dict['rcnn_reg'] = rcnn_reg
            self.forward_ret_dict = targets_dict
        return batch_dict

    def _point_net(self, pooled: torch.Tensor) -> torch.Tensor:
        """(BM, S, 5 + C) -> (BM, C', 1): xyz-up + merge with the point features, then the SA levels.

        Eval (no gradients, BN statistics fixed) runs channels-last in chunks of RoIs; training runs the
        1x1 convolutions in OpenPCDet's (BM, C, S, 1) layout, whose rounding the train-mode BatchNorms of
        the SA levels would otherwise amplify into differences from OpenPCDet's gradients."""
        if mlp_rows.can_chunk(self.xyz_up_layer) and mlp_rows.can_chunk(self.merge_down_layer):
            return self._point_net_rows(pooled)
        prefix = NUM_PREFIX_CHANNELS
        xyz_input = pooled[..., 0:prefix].transpose(1, 2).unsqueeze(dim=3).contiguous()  # (BM, 5, S, 1)
        xyz_features = self.xyz_up_layer(xyz_input)  # (BM, C, S, 1)
        point_features = pooled[..., prefix:].transpose(1, 2).unsqueeze(dim=3)  # (BM, C, S, 1)
        merged = self.merge_down_layer(torch.cat((xyz_features, point_features), dim=1))  # (BM, C, S, 1)
        xyz, features = pooled[..., 0:3].contiguous(), merged.squeeze(dim=3).contiguous()
        for sa_module in self.SA_modules:
            xyz, features = sa_module(xyz, features)
        return features

    def _point_net_rows(self, pooled: torch.Tensor) -> torch.Tensor:
        """`_point_net` channels-last on the pooled rows, xyz-up and merge chunk by chunk of RoIs."""
        prefix = NUM_PREFIX_CHANNELS
        num_rois, sampled, width = pooled.shape
        rows = pooled.reshape(num_rois * sampled, width)  # one row per pooled point

        def make_rows(g0: int, g1: int) -> torch.Tensor:  # rows of RoIs g0..g1-1: [xyz-up features, point features]
            part = rows[g0 * sampled:g1 * sampled]
            xyz_features = mlp_rows.apply_layers(self.xyz_up_layer, part[:, 0:prefix])  # (r, C)
            return torch.cat((xyz_features, part[:, prefix:]), dim=1)  # (r, 2C)
        merged = mlp_rows.grouped_mlp(self.merge_down_layer, make_rows, num_rois, sampled, 2 * (width - prefix),
                                      pool_method=None)  # (BM * S, C)
        xyz, features = pooled[..., 0:3].contiguous(), merged.view(num_rois, sampled, -1)  # (BM, S, 3), (BM, S, C)
        for sa_module in self.SA_modules:
            xyz, features = sa_module.forward_channels_last(xyz, features)
        return features.view(num_rois, -1, 1)  # (BM, 1, C') -> (BM, C', 1), the same memory
