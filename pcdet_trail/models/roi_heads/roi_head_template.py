"""`RoIHeadTemplate`: what every second stage shares (the semantics of OpenPCDet's
`pcdet/models/roi_heads/roi_head_template.py`).

* `proposal_layer`: first-stage `batch_box_preds`/`batch_cls_preds` -> NMS -> `rois` (B, NMS_POST_MAXSIZE, 7 + C),
  `roi_scores`, `roi_labels` (1-based), `has_class_labels`;
* `assign_targets`: `ProposalTargetLayer` sampling, then each RoI's gt box in the RoI's canonical frame
  (centre at the origin, heading along +x, the gt heading flipped into (-pi/2, pi/2));
* `get_loss`: RoI classification (BCE or CE), box residual smooth-L1 (+ corner loss);
* `generate_predicted_boxes`: residuals back to LiDAR-frame boxes.
"""
from __future__ import annotations

from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from pcdet_trail.models.model_utils.model_nms_utils import class_agnostic_nms
from pcdet_trail.utils import box_coder_utils, common_utils, loss_utils

from .target_assigner.proposal_target_layer import ProposalTargetLayer


def _box_coder(target_cfg):
    name = target_cfg.BOX_CODER
    coder = getattr(box_coder_utils, name, None)
    if coder is None or not isinstance(coder, type):
        raise ValueError(f"ROI_HEAD.TARGET_CONFIG.BOX_CODER '{name}' is not a coder of pcdet_trail.utils.box_coder_utils")
    return coder(**target_cfg.get('BOX_CODER_CONFIG', {}))


def to_local_frame(boxes: torch.Tensor, rois: torch.Tensor) -> torch.Tensor:
    """LiDAR-frame boxes (B, M, 7 + C) into the frames of their RoIs (B, M, 7 + C): subtract the RoI
    centre and heading (mod 2 pi), rotate by minus the heading."""
    batch_size, num_rois, channels = boxes.shape
    roi_ry = rois[:, :, 6] % (2 * np.pi)
    local = boxes.clone()
    local[:, :, 0:3] = local[:, :, 0:3] - rois[:, :, 0:3]
    local[:, :, 6] = local[:, :, 6] - roi_ry
    local = common_utils.rotate_points_along_z(local.view(-1, 1, channels), -roi_ry.view(-1))
    return local.view(batch_size, num_rois, channels)


def flip_heading_to_half_pi(heading: torch.Tensor) -> torch.Tensor:
    """Heading residuals folded by pi into [-pi/2, pi/2] (a box and its reversed twin are the same box)."""
    heading = heading % (2 * np.pi)
    opposite = (heading > np.pi * 0.5) & (heading < np.pi * 1.5)
    heading = torch.where(opposite, (heading + np.pi) % (2 * np.pi), heading)
    heading = torch.where(heading > np.pi, heading - 2 * np.pi, heading)
    return torch.clamp(heading, min=-np.pi / 2, max=np.pi / 2)


def shared_fc_layers(pre_channel: int, widths: Sequence[int], dp_ratio: float) -> Tuple[nn.Sequential, int]:
    """[Conv1d(k=1, no bias) -> BN -> ReLU] per width, Dropout between them when DP_RATIO > 0 (OpenPCDet's
    `shared_fc_layer` of the RoI heads) -> (layers, output channels)."""
    layers = []
    for k, width in enumerate(widths):
        layers += [nn.Conv1d(pre_channel, width, kernel_size=1, bias=False), nn.BatchNorm1d(width), nn.ReLU()]
        pre_channel = width
        if k != len(widths) - 1 and dp_ratio > 0:
            layers.append(nn.Dropout(dp_ratio))
    return nn.Sequential(*layers), pre_channel


class RoIHeadTemplate(nn.Module):
    """Base of the RoI heads; a subclass builds its pooling and FC layers and fills `forward_ret_dict`
    (targets + `rcnn_cls` (BN, 1 or K), `rcnn_reg` (BN, code_size)) in training."""

    def __init__(self, num_class: int, model_cfg, **kwargs):
        super().__init__()
        for key in ('TARGET_CONFIG', 'LOSS_CONFIG', 'NMS_CONFIG'):
            if key not in model_cfg:
                raise KeyError(f"ROI_HEAD.{key} is missing from the cfg")
        self.model_cfg = model_cfg
        self.num_class = num_class
        self.box_coder = _box_coder(model_cfg.TARGET_CONFIG)
        self.proposal_target_layer = ProposalTargetLayer(roi_sampler_cfg=model_cfg.TARGET_CONFIG)
        self.build_losses(model_cfg.LOSS_CONFIG)
        self.forward_ret_dict: Optional[dict] = None

    def build_losses(self, losses_cfg) -> None:
        self.add_module('reg_loss_func',
                        loss_utils.WeightedSmoothL1Loss(code_weights=losses_cfg.LOSS_WEIGHTS['code_weights']))

    def init_weights(self, weight_init: str = 'xavier') -> None:
        """Conv1d / Conv2d weights by `weight_init` (kaiming / xavier / normal), zero biases, the last regression layer
        N(0, 0.001) (OpenPCDet's PartA2FCHead / PointRCNNHead / PVRCNNHead `init_weights`)."""
        init_funcs = {'kaiming': nn.init.kaiming_normal_, 'xavier': nn.init.xavier_normal_,
                      'normal': lambda w: nn.init.normal_(w, mean=0, std=0.001)}
        if weight_init not in init_funcs:
            raise ValueError(f"weight_init must be one of {', '.join(init_funcs)}, got {weight_init!r}")
        for m in self.modules():
            if isinstance(m, (nn.Conv1d, nn.Conv2d)):
                init_funcs[weight_init](m.weight)
                if m.bias is not None:
                    nn.init.constant_(m.bias, 0)
        nn.init.normal_(self.reg_layers[-1].weight, mean=0, std=0.001)

    def make_fc_layers(self, input_channels: int, output_channels: int, fc_list: Sequence[int]) -> nn.Sequential:
        """[Conv1d(k=1, no bias) -> BN -> ReLU (-> Dropout after the first when DP_RATIO >= 0)] * len(fc_list)
        -> Conv1d(k=1, bias)."""
        layers = []
        pre_channel = input_channels
        for k, channels in enumerate(fc_list):
            layers += [nn.Conv1d(pre_channel, channels, kernel_size=1, bias=False), nn.BatchNorm1d(channels), nn.ReLU()]
            pre_channel = channels
            if self.model_cfg.DP_RATIO >= 0 and k == 0:
                layers.append(nn.Dropout(self.model_cfg.DP_RATIO))
        layers.append(nn.Conv1d(pre_channel, output_channels, kernel_size=1, bias=True))
        return nn.Sequential(*layers)

    # ------------------------------------------------------------------------------------------ proposals
    @torch.no_grad()
    def proposal_layer(self, batch_dict: dict, nms_config) -> dict:
        """NMS of the first-stage boxes per sample; skipped when `rois` are already given.

        batch_box_preds (B, A, 7 + C) with batch_cls_preds (B, A, K), or flat (N, ...) with `batch_index`
        -> rois (B, NMS_POST_MAXSIZE, 7 + C), roi_scores (B, P) (raw max score), roi_labels (B, P) 1-based.
        """
        if batch_dict.get('rois', None) is not None:
            return batch_dict
        if nms_config.MULTI_CLASSES_NMS:
            raise ValueError("ROI_HEAD.NMS_CONFIG.MULTI_CLASSES_NMS: True is not supported (as in OpenPCDet); use False")
        batch_size = batch_dict['batch_size']
        box_preds_all, cls_preds_all = batch_dict['batch_box_preds'], batch_dict['batch_cls_preds']
        batch_index = batch_dict.get('batch_index', None)
        expected_dim = 2 if batch_index is not None else 3
        if cls_preds_all.dim() != expected_dim:
            raise ValueError(f"batch_cls_preds must have {expected_dim} dims "
                             f"({'with' if batch_index is not None else 'without'} batch_index), "
                             f"got {tuple(cls_preds_all.shape)}")
        num_post = nms_config.NMS_POST_MAXSIZE
        rois = box_preds_all.new_zeros((batch_size, num_post, box_preds_all.shape[-1]))
        roi_scores = box_preds_all.new_zeros((batch_size, num_post))
        roi_labels = box_preds_all.new_zeros((batch_size, num_post), dtype=torch.long)
        for index in range(batch_size):
            mask = (batch_index == index) if batch_index is not None else index
            box_preds, cls_preds = box_preds_all[mask], cls_preds_all[mask]
            scores, labels = torch.max(cls_preds, dim=1)
            selected, _ = class_agnostic_nms(box_scores=scores, box_preds=box_preds, nms_config=nms_config)
            rois[index, :len(selected)] = box_preds[selected]
            roi_scores[index, :len(selected)] = scores[selected]
            roi_labels[index, :len(selected)] = labels[selected]
        batch_dict['rois'] = rois
        batch_dict['roi_scores'] = roi_scores
        batch_dict['roi_labels'] = roi_labels + 1
        batch_dict['has_class_labels'] = cls_preds_all.shape[-1] > 1
        batch_dict.pop('batch_index', None)
        return batch_dict

    def assign_targets(self, batch_dict: dict) -> Dict[str, torch.Tensor]:
        """Sampled RoIs and their targets; `gt_of_rois` in the RoI frames, `gt_of_rois_src` as sampled."""
        with torch.no_grad():
            targets_dict = self.proposal_target_layer(batch_dict)
        gt_of_rois = targets_dict['gt_of_rois']  # (B, M, 7 + C + 1)
        targets_dict['gt_of_rois_src'] = gt_of_rois.clone().detach()
        local = to_local_frame(gt_of_rois, targets_dict['rois'])
        local[:, :, 6] = flip_heading_to_half_pi(local[:, :, 6])
        targets_dict['gt_of_rois'] = local
        return targets_dict

    # ---------------------------------------------------------------------------------------------- losses
    def get_box_reg_layer_loss(self, forward_ret_dict: dict) -> Tuple[torch.Tensor, dict]:
        loss_cfgs = self.model_cfg.LOSS_CONFIG
        if loss_cfgs.REG_LOSS != 'smooth-l1':
            raise ValueError(f"ROI_HEAD.LOSS_CONFIG.REG_LOSS must be 'smooth-l1', got {loss_cfgs.REG_LOSS!r}")
        code_size = self.box_coder.code_size
        fg_mask = forward_ret_dict['reg_valid_mask'].view(-1) > 0  # (BM,)
        fg_sum = int(fg_mask.long().sum().item())
        gt_local = forward_ret_dict['gt_of_rois'][..., 0:code_size].reshape(-1, code_size)  # (BM, code)
        gt_src = forward_ret_dict['gt_of_rois_src'][..., 0:code_size].reshape(-1, code_size)
        rcnn_reg = forward_ret_dict['rcnn_reg']  # (BM, code)
        rois = forward_ret_dict['rois'].reshape(-1, code_size)
        num_rois = gt_local.shape[0]

        rois_anchor = rois.clone().detach()
        rois_anchor[:, 0:3] = 0
        rois_anchor[:, 6] = 0
        reg_targets = self.box_coder.encode_torch(gt_local, rois_anchor)  # (BM, code)
        loss_reg = self.reg_loss_func(rcnn_reg.view(num_rois, -1).unsqueeze(0), reg_targets.unsqueeze(0))
        loss_reg = (loss_reg.view(num_rois, -1) * fg_mask.unsqueeze(-1).float()).sum() / max(fg_sum, 1)
        loss_reg = loss_reg * loss_cfgs.LOSS_WEIGHTS['rcnn_reg_weight']
        tb_dict = {'rcnn_loss_reg': loss_reg.item()}

        if loss_cfgs.CORNER_LOSS_REGULARIZATION and fg_sum > 0:
            fg_rois = rois[fg_mask]  # (F, code)
            pred_boxes = self.decode_in_rois(rcnn_reg.view(num_rois, -1)[fg_mask], fg_rois)
            loss_corner = loss_utils.get_corner_loss_lidar(pred_boxes[:, 0:7], gt_src[fg_mask][:, 0:7]).mean()
            loss_corner = loss_corner * loss_cfgs.LOSS_WEIGHTS['rcnn_corner_weight']
            loss_reg = loss_reg + loss_corner
            tb_dict['rcnn_loss_corner'] = loss_corner.item()
        return loss_reg, tb_dict

    def get_box_cls_layer_loss(self, forward_ret_dict: dict) -> Tuple[torch.Tensor, dict]:
        loss_cfgs = self.model_cfg.LOSS_CONFIG
        rcnn_cls = forward_ret_dict['rcnn_cls']
        labels = forward_ret_dict['rcnn_cls_labels'].view(-1)
        if loss_cfgs.CLS_LOSS == 'BinaryCrossEntropy':
            # ignored RoIs (label -1) are masked below; torch >= 2 rejects targets outside [0, 1]
            batch_loss = F.binary_cross_entropy(torch.sigmoid(rcnn_cls.view(-1)), labels.float().clamp(min=0),
                                                reduction='none')
        elif loss_cfgs.CLS_LOSS == 'CrossEntropy':
            batch_loss = F.cross_entropy(rcnn_cls, labels.long(), reduction='none', ignore_index=-1)
        else:
            raise ValueError(f"ROI_HEAD.LOSS_CONFIG.CLS_LOSS must be 'BinaryCrossEntropy' or 'CrossEntropy', "
                             f"got {loss_cfgs.CLS_LOSS!r}")
        valid = (labels >= 0).float()
        loss_cls = (batch_loss * valid).sum() / torch.clamp(valid.sum(), min=1.0)
        loss_cls = loss_cls * loss_cfgs.LOSS_WEIGHTS['rcnn_cls_weight']
        return loss_cls, {'rcnn_loss_cls': loss_cls.item()}

    def get_loss(self, tb_dict: Optional[dict] = None) -> Tuple[torch.Tensor, dict]:
        """rcnn_loss = cls + reg (+ corner); tb_dict gains rcnn_loss_cls/_reg/_corner and rcnn_loss."""
        tb_dict = {} if tb_dict is None else tb_dict
        if self.forward_ret_dict is None:
            raise RuntimeError(f"{type(self).__name__}.get_loss() needs a training-mode forward first")
        loss_cls, cls_tb = self.get_box_cls_layer_loss(self.forward_ret_dict)
        loss_reg, reg_tb = self.get_box_reg_layer_loss(self.forward_ret_dict)
        rcnn_loss = loss_cls + loss_reg
        tb_dict.update(cls_tb)
        tb_dict.update(reg_tb)
        tb_dict['rcnn_loss'] = rcnn_loss.item()
        return rcnn_loss, tb_dict

    # ------------------------------------------------------------------------------------------- decoding
    def decode_in_rois(self, box_preds: torch.Tensor, rois: torch.Tensor) -> torch.Tensor:
        """Residuals (N, code) relative to the RoIs (N, code) -> LiDAR-frame boxes (N, code)."""
        local_rois = rois.clone().detach()
        local_rois[:, 0:3] = 0
        boxes = self.box_coder.decode_torch(box_preds.unsqueeze(0), local_rois.unsqueeze(0)).view(-1, box_preds.shape[-1])
        boxes = common_utils.rotate_points_along_z(boxes.unsqueeze(1), rois[:, 6]).squeeze(1)
        boxes[:, 0:3] = boxes[:, 0:3] + rois[:, 0:3]
        return boxes

    def generate_predicted_boxes(self, batch_size: int, rois: torch.Tensor, cls_preds: torch.Tensor,
                                 box_preds: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """rois (B, N, 7 + C), cls_preds (BN, K), box_preds (BN, code) ->
        batch_cls_preds (B, N, K), batch_box_preds (B, N, code)."""
        code_size = self.box_coder.code_size
        batch_cls_preds = cls_preds.view(batch_size, -1, cls_preds.shape[-1])
        boxes = self.decode_in_rois(box_preds.view(-1, code_size), rois.reshape(-1, rois.shape[-1]))
        return batch_cls_preds, boxes.view(batch_size, -1, code_size)
