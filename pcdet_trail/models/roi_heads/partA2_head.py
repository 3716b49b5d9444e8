"""`PartA2FCHead`: Part-A2's part-aggregation RoI head (the semantics of OpenPCDet's
`pcdet/models/roi_heads/partA2_head.py`).

Each RoI is cut into POOL_SIZE^3 voxels in its own frame (`RoIAwarePool3d`, `pcdet_trail.ops.roiaware_pool3d`):
the part features [part offset (3) or, with DISABLE_PART, the point xyz; segmentation score (1)] are
avg-pooled and the backbone's `point_features` max-pooled per voxel, empty voxels staying zero. The non-empty
voxels of all RoIs form two sparse tensors (batch index = RoI), two submanifold conv stacks (`conv_part`,
`conv_rpn`, NUM_FEATURES / 2 channels each) run over them, their concatenation is scattered back to the dense
(RoI, NUM_FEATURES, P, P, P) grid, flattened and sent through SHARED_FC, then CLS_FC -> `rcnn_cls`,
REG_FC -> `rcnn_reg`.
"""
from __future__ import annotations

from functools import partial
from typing import Tuple

import torch
import torch.nn as nn

from pcdet_trail.models.backbones_3d.spconv_backbone import post_act_block
from pcdet_trail.ops import spconv
from pcdet_trail.ops.roiaware_pool3d import roiaware_pool3d_utils

from .roi_head_template import RoIHeadTemplate, shared_fc_layers

_BN = partial(nn.BatchNorm1d, eps=1e-3, momentum=0.01)


def subm_stack(c_in: int, c_out: int, keys: Tuple[str, str]) -> spconv.SparseSequential:
    """Two 3x3x3 submanifold blocks c_in -> 64 -> c_out (BN eps 1e-3, momentum 0.01)."""
    return spconv.SparseSequential(
        post_act_block(c_in, 64, 3, norm_fn=_BN, padding=1, indice_key=keys[0]),
        post_act_block(64, c_out, 3, norm_fn=_BN, padding=1, indice_key=keys[1]),
    )


def fake_sparse_idx(sparse_idx: torch.Tensor, batch_size_rcnn: int) -> torch.Tensor:
    """(RoI, 4) [roi, 0, 0, 0]: one voxel per RoI, so that the BatchNorms see at least two values per channel
    when (almost) every RoI is empty."""
    zeros = sparse_idx.new_zeros((batch_size_rcnn, 3))
    rois = torch.arange(batch_size_rcnn, device=sparse_idx.device).to(sparse_idx.dtype).view(-1, 1)
    return torch.cat((rois, zeros), dim=1)


class PartA2FCHead(RoIHeadTemplate):
    """RoI head of Part-A2; keys read: rois (or first-stage box preds), point_coords, point_features,
    point_cls_scores, point_part_offset; written: rois, roi_labels, batch_cls_preds/batch_box_preds (eval)."""

    def __init__(self, input_channels: int, model_cfg, num_class: int = 1, **kwargs):
        super().__init__(num_class=num_class, model_cfg=model_cfg)
        self.SA_modules = nn.ModuleList()  # empty, as OpenPCDet's (no state_dict keys)
        pool_cfg = model_cfg.ROI_AWARE_POOL
        c0 = pool_cfg.NUM_FEATURES // 2
        self.conv_part = subm_stack(4, c0, ('rcnn_subm1', 'rcnn_subm1_1'))
        self.conv_rpn = subm_stack(input_channels, c0, ('rcnn_subm2', 'rcnn_subm1_2'))
        pre_channel = pool_cfg.NUM_FEATURES * pool_cfg.POOL_SIZE ** 3
        self.shared_fc_layer, pre_channel = shared_fc_layers(pre_channel, model_cfg.SHARED_FC, model_cfg.DP_RATIO)
        self.cls_layers = self.make_fc_layers(input_channels=pre_channel, output_channels=self.num_class,
                                              fc_list=model_cfg.CLS_FC)
        self.reg_layers = self.make_fc_layers(input_channels=pre_channel,
                                              output_channels=self.box_coder.code_size * self.num_class,
                                              fc_list=model_cfg.REG_FC)
        self.roiaware_pool3d_layer = roiaware_pool3d_utils.RoIAwarePool3d(
            out_size=pool_cfg.POOL_SIZE, max_pts_each_voxel=pool_cfg.MAX_POINTS_PER_VOXEL)
        self.init_weights(weight_init='xavier')

    # ------------------------------------------------------------------------------------------- pooling
    def part_features(self, batch_dict: dict) -> torch.Tensor:
        """(N, 4): [part offset or xyz (zeroed where the score < SEG_MASK_SCORE_THRESH), detached score]."""
        first = batch_dict['point_coords'][:, 1:4] if self.model_cfg.get('DISABLE_PART', False) \
            else batch_dict['point_part_offset']
        features = torch.cat((first, batch_dict['point_cls_scores'].view(-1, 1).detach()), dim=1)  # (N, 4)
        features[features[:, -1] < self.model_cfg.SEG_MASK_SCORE_THRESH, 0:3] = 0
        return features

    def roiaware_pool(self, batch_dict: dict) -> Tuple[torch.Tensor, torch.Tensor]:
        """-> (pooled part features (B * N_roi, P, P, P, 4) avg, pooled point features (B * N_roi, P, P, P, C) max)."""
        batch_idx = batch_dict['point_coords'][:, 0]
        point_coords = batch_dict['point_coords'][:, 1:4]  # (N, 3)
        point_features = batch_dict['point_features']  # (N, C)
        part_features = self.part_features(batch_dict)  # (N, 4)
        rois = batch_dict['rois']  # (B, N_roi, 7 + C)
        pooled_part, pooled_rpn = [], []
        for bs_idx in range(batch_dict['batch_size']):
            mask = batch_idx == bs_idx
            roi = rois[bs_idx][:, 0:7].contiguous()  # (N_roi, 7)
            pooled_part.append(self.roiaware_pool3d_layer(roi, point_coords[mask], part_features[mask],
                                                          pool_method='avg'))
            pooled_rpn.append(self.roiaware_pool3d_layer(roi, point_coords[mask], point_features[mask],
                                                         pool_method='max'))
        return torch.cat(pooled_part, dim=0), torch.cat(pooled_rpn, dim=0)

    def sparse_features(self, pooled_part: torch.Tensor, pooled_rpn: torch.Tensor, targets_dict=None):
        """Non-empty voxels of the pooled grids (B N, P, P, P, C) as two SparseConvTensors of RoI batches.

        Fewer than 3 non-empty voxels in all fall back to `fake_sparse_idx`; in training those RoIs are
        then ignored (rcnn_cls_labels and reg_valid_mask set to -1)."""
        batch_size_rcnn = pooled_part.shape[0]
        sparse_shape = list(pooled_part.shape[1:4])
        sparse_idx = pooled_part.sum(dim=-1).nonzero()  # (K, 4) [roi, x, y, z]
        if sparse_idx.shape[0] < 3:
            sparse_idx = fake_sparse_idx(sparse_idx, batch_size_rcnn)
            if targets_dict is not None:
                targets_dict['rcnn_cls_labels'].fill_(-1)
                targets_dict['reg_valid_mask'].fill_(-1)
        index = tuple(sparse_idx.unbind(1))
        coords = sparse_idx.int().contiguous()
        part = spconv.SparseConvTensor(pooled_part[index], coords, sparse_shape, batch_size_rcnn)
        rpn = spconv.SparseConvTensor(pooled_rpn[index], coords, sparse_shape, batch_size_rcnn)
        return part, rpn

    def fc_heads(self, shared: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """shared (B N, NUM_FEATURES * P^3, 1) -> (rcnn_cls (B N, 1 or K), rcnn_reg (B N, code))."""
        shared = self.shared_fc_layer(shared)  # (B N, SHARED_FC[-1], 1)
        rcnn_cls = self.cls_layers(shared).transpose(1, 2).contiguous().squeeze(dim=1)
        rcnn_reg = self.reg_layers(shared).transpose(1, 2).contiguous().squeeze(dim=1)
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

        pooled_part, pooled_rpn = self.roiaware_pool(batch_dict)  # (B N, P, P, P, 4), (B N, P, P, P, C)
        part, rpn = self.sparse_features(pooled_part, pooled_rpn, targets_dict)
        x_part = self.conv_part(part)  # (K, c0)
        x_rpn = self.conv_rpn(rpn)  # (K, c0)
        merged = x_rpn.replace_feature(torch.cat((x_rpn.features, x_part.features), dim=1))  # (K, 2 c0)
        batch_size_rcnn = pooled_part.shape[0]
        shared = merged.dense().view(batch_size_rcnn, -1, 1)  # (B N, 2 c0 * P^3, 1), channel-major
        rcnn_cls, rcnn_reg = self.fc_heads(shared)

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
