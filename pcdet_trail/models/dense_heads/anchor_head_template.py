"""Shared machinery of the anchor heads (OpenPCDet's `AnchorHeadTemplate`): anchors, target assignment,
the three RPN losses and box decoding with the direction classifier."""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn as nn

from pcdet_trail.utils import box_coder_utils, common_utils, loss_utils
from pcdet_trail.utils.errors import ConfigError
from .target_assigner.anchor_generator import AnchorGenerator
from .target_assigner.axis_aligned_target_assigner import AxisAlignedTargetAssigner


class AnchorHeadTemplate(nn.Module):
    def __init__(self, model_cfg, num_class: int, class_names: Sequence[str], grid_size, point_cloud_range,
                 predict_boxes_when_training):
        super().__init__()
        self.model_cfg = model_cfg
        self.num_class = num_class
        self.class_names = class_names
        self.predict_boxes_when_training = predict_boxes_when_training
        self.use_multihead = self.model_cfg.get('USE_MULTIHEAD', False)

        anchor_target_cfg = self.model_cfg.TARGET_ASSIGNER_CONFIG
        coder_name = anchor_target_cfg.BOX_CODER
        if not hasattr(box_coder_utils, coder_name):
            raise ConfigError(f"TARGET_ASSIGNER_CONFIG.BOX_CODER '{coder_name}' is not a box coder of "
                              f"pcdet_trail.utils.box_coder_utils")
        self.box_coder = getattr(box_coder_utils, coder_name)(
            num_dir_bins=anchor_target_cfg.get('NUM_DIR_BINS', 6),
            **anchor_target_cfg.get('BOX_CODER_CONFIG', {})
        )

        anchors, self.num_anchors_per_location = self.generate_anchors(
            self.model_cfg.ANCHOR_GENERATOR_CONFIG, grid_size=grid_size, point_cloud_range=point_cloud_range,
            anchor_ndim=self.box_coder.code_size
        )
        self._num_anchor_sets = len(anchors)
        for i, anchor in enumerate(anchors):
            # non-persistent buffers: they follow .to()/.cuda() but stay out of the state_dict, as in OpenPCDet
            self.register_buffer(f'_anchors_{i}', anchor, persistent=False)
        self.target_assigner = self.get_target_assigner(anchor_target_cfg)

        self.forward_ret_dict = {}
        self.build_losses(self.model_cfg.LOSS_CONFIG)

    @property
    def anchors(self) -> List[torch.Tensor]:
        """Per anchor set: (nz, ny, nx, n_size, n_rot, code_size), on the module's device."""
        return [getattr(self, f'_anchors_{i}') for i in range(self._num_anchor_sets)]

    @anchors.setter
    def anchors(self, anchors: Sequence[torch.Tensor]) -> None:
        """`head.anchors = [...]` as in OpenPCDet; the tensors stay non-persistent buffers (follow `.to()`)."""
        if isinstance(anchors, torch.Tensor) or not all(isinstance(a, torch.Tensor) for a in anchors):
            raise TypeError("head.anchors must be a list of tensors (one per anchor set)")
        for i in range(self._num_anchor_sets):
            delattr(self, f'_anchors_{i}')
        self._num_anchor_sets = len(anchors)
        for i, anchor in enumerate(anchors):
            self.register_buffer(f'_anchors_{i}', anchor, persistent=False)

    @staticmethod
    def generate_anchors(anchor_generator_cfg, grid_size, point_cloud_range,
                         anchor_ndim: int = 7) -> Tuple[List[torch.Tensor], List[int]]:
        anchor_generator = AnchorGenerator(anchor_range=point_cloud_range,
                                           anchor_generator_config=anchor_generator_cfg)
        grid_xy = np.asarray(grid_size)[:2]
        feature_map_size = [grid_xy // config['feature_map_stride'] for config in anchor_generator_cfg]
        anchors_list, num_anchors_per_location_list = anchor_generator.generate_anchors(feature_map_size)
        if anchor_ndim != 7:
            anchors_list = [torch.cat((a, a.new_zeros([*a.shape[:-1], anchor_ndim - 7])), dim=-1)
                            for a in anchors_list]
        return anchors_list, num_anchors_per_location_list

    def get_target_assigner(self, anchor_target_cfg):
        if anchor_target_cfg.NAME != 'AxisAlignedTargetAssigner':
            raise ConfigError(f"TARGET_ASSIGNER_CONFIG.NAME '{anchor_target_cfg.NAME}' is not supported; "
                              f"expected 'AxisAlignedTargetAssigner'")
        return AxisAlignedTargetAssigner(
            model_cfg=self.model_cfg, class_names=self.class_names, box_coder=self.box_coder,
            match_height=anchor_target_cfg.MATCH_HEIGHT,
        )

    def build_losses(self, losses_cfg) -> None:
        self.add_module('cls_loss_func', loss_utils.SigmoidFocalClassificationLoss(alpha=0.25, gamma=2.0))
        reg_loss_name = losses_cfg.get('REG_LOSS_TYPE', None) or 'WeightedSmoothL1Loss'
        if reg_loss_name not in ('WeightedSmoothL1Loss', 'WeightedL1Loss'):
            raise ConfigError(f"LOSS_CONFIG.REG_LOSS_TYPE '{reg_loss_name}' is not supported; "
                              f"expected WeightedSmoothL1Loss or WeightedL1Loss")
        self.add_module('reg_loss_func',
                        getattr(loss_utils, reg_loss_name)(code_weights=losses_cfg.LOSS_WEIGHTS['code_weights']))
        self.add_module('dir_loss_func', loss_utils.WeightedCrossEntropyLoss())

    def assign_targets(self, gt_boxes: torch.Tensor) -> Dict[str, torch.Tensor]:
        """gt_boxes: (B, M, 8) -> box_cls_labels (B, A), box_reg_targets (B, A, code), reg_weights (B, A)."""
        return self.target_assigner.assign_targets(self.anchors, gt_boxes)

    def _flat_anchors(self) -> torch.Tensor:
        """All anchors as (A, code_size), in the order of the flattened predictions."""
        if self.use_multihead:
            anchors = torch.cat([a.permute(3, 4, 0, 1, 2, 5).contiguous().view(-1, a.shape[-1])
                                 for a in self.anchors], dim=0)
        else:
            anchors = torch.cat(self.anchors, dim=-3)
        return anchors.view(-1, anchors.shape[-1])

    # ---------------------------------------------------------------------------------------- losses
    def get_cls_layer_loss(self) -> Tuple[torch.Tensor, dict]:
        cls_preds = self.forward_ret_dict['cls_preds']
        box_cls_labels = self.forward_ret_dict['box_cls_labels']  # (B, A)
        batch_size = int(cls_preds.shape[0])
        cared = box_cls_labels >= 0
        positives = box_cls_labels > 0
        negatives = box_cls_labels == 0
        cls_weights = (negatives * 1.0 + positives * 1.0).float()
        if self.num_class == 1:  # class agnostic
            box_cls_labels = torch.where(positives, torch.ones_like(box_cls_labels), box_cls_labels)

        pos_normalizer = positives.sum(1, keepdim=True).float()
        cls_weights /= torch.clamp(pos_normalizer, min=1.0)
        cls_targets = (box_cls_labels * cared.type_as(box_cls_labels)).long()  # (B, A), 0 = background
        one_hot_targets = torch.zeros(*cls_targets.shape, self.num_class + 1, dtype=cls_preds.dtype,
                                      device=cls_targets.device)
        one_hot_targets.scatter_(-1, cls_targets.unsqueeze(dim=-1), 1.0)
        one_hot_targets = one_hot_targets[..., 1:]
        cls_preds = cls_preds.view(batch_size, -1, self.num_class)
        cls_loss_src = self.cls_loss_func(cls_preds, one_hot_targets, weights=cls_weights)  # (B, A, K)
        cls_loss = cls_loss_src.sum() / batch_size
        cls_loss = cls_loss * self.model_cfg.LOSS_CONFIG.LOSS_WEIGHTS['cls_weight']
        return cls_loss, {'rpn_loss_cls': cls_loss.item()}

    @staticmethod
    def add_sin_difference(boxes1: torch.Tensor, boxes2: torch.Tensor, dim: int = 6):
        """Replace the heading columns by sin(a)cos(b) and cos(a)sin(b): their difference is sin(a - b)."""
        if dim == -1:
            raise ValueError("add_sin_difference: dim must index the heading column, not -1")
        rad_pred_encoding = torch.sin(boxes1[..., dim:dim + 1]) * torch.cos(boxes2[..., dim:dim + 1])
        rad_tg_encoding = torch.cos(boxes1[..., dim:dim + 1]) * torch.sin(boxes2[..., dim:dim + 1])
        boxes1 = torch.cat([boxes1[..., :dim], rad_pred_encoding, boxes1[..., dim + 1:]], dim=-1)
        boxes2 = torch.cat([boxes2[..., :dim], rad_tg_encoding, boxes2[..., dim + 1:]], dim=-1)
        return boxes1, boxes2

    @staticmethod
    def get_direction_target(anchors: torch.Tensor, reg_targets: torch.Tensor, one_hot: bool = True,
                             dir_offset: float = 0, num_bins: int = 2) -> torch.Tensor:
        """Bin of the gt heading (anchor heading + residual) shifted by dir_offset: (B, A[, num_bins])."""
        batch_size = reg_targets.shape[0]
        anchors = anchors.view(batch_size, -1, anchors.shape[-1])
        rot_gt = reg_targets[..., 6] + anchors[..., 6]
        offset_rot = common_utils.limit_period(rot_gt - dir_offset, 0, 2 * np.pi)
        dir_cls_targets = torch.floor(offset_rot / (2 * np.pi / num_bins)).long()
        dir_cls_targets = torch.clamp(dir_cls_targets, min=0, max=num_bins - 1)
        if one_hot:
            dir_targets = torch.zeros(*dir_cls_targets.shape, num_bins, dtype=anchors.dtype,
                                      device=dir_cls_targets.device)
            dir_targets.scatter_(-1, dir_cls_targets.unsqueeze(dim=-1), 1.0)
            dir_cls_targets = dir_targets
        return dir_cls_targets

    def get_box_reg_layer_loss(self) -> Tuple[torch.Tensor, dict]:
        box_preds = self.forward_ret_dict['box_preds']
        box_dir_cls_preds = self.forward_ret_dict.get('dir_cls_preds', None)
        box_reg_targets = self.forward_ret_dict['box_reg_targets']
        box_cls_labels = self.forward_ret_dict['box_cls_labels']
        batch_size = int(box_preds.shape[0])

        positives = box_cls_labels > 0
        reg_weights = positives.float()
        reg_weights /= torch.clamp(positives.sum(1, keepdim=True).float(), min=1.0)

        anchors = self._flat_anchors().view(1, -1, self.box_coder.code_size).repeat(batch_size, 1, 1)
        code_dim = box_preds.shape[-1] if self.use_multihead else box_preds.shape[-1] // self.num_anchors_per_location
        box_preds = box_preds.view(batch_size, -1, code_dim)
        box_preds_sin, reg_targets_sin = self.add_sin_difference(box_preds, box_reg_targets)
        loc_loss_src = self.reg_loss_func(box_preds_sin, reg_targets_sin, weights=reg_weights)  # (B, A, code)
        loc_loss = loc_loss_src.sum() / batch_size
        loc_loss = loc_loss * self.model_cfg.LOSS_CONFIG.LOSS_WEIGHTS['loc_weight']
        box_loss = loc_loss
        tb_dict = {'rpn_loss_loc': loc_loss.item()}

        if box_dir_cls_preds is not None:
            dir_targets = self.get_direction_target(
                anchors, box_reg_targets, dir_offset=self.model_cfg.DIR_OFFSET, num_bins=self.model_cfg.NUM_DIR_BINS
            )
            dir_logits = box_dir_cls_preds.view(batch_size, -1, self.model_cfg.NUM_DIR_BINS)
            weights = positives.type_as(dir_logits)
            weights /= torch.clamp(weights.sum(-1, keepdim=True), min=1.0)
            dir_loss = self.dir_loss_func(dir_logits, dir_targets, weights=weights)
            dir_loss = dir_loss.sum() / batch_size
            dir_loss = dir_loss * self.model_cfg.LOSS_CONFIG.LOSS_WEIGHTS['dir_weight']
            box_loss = box_loss + dir_loss
            tb_dict['rpn_loss_dir'] = dir_loss.item()
        return box_loss, tb_dict

    def get_loss(self) -> Tuple[torch.Tensor, dict]:
        """rpn_loss = cls + loc (+ dir); tb_dict keys rpn_loss_cls, rpn_loss_loc, rpn_loss_dir, rpn_loss."""
        if 'box_cls_labels' not in self.forward_ret_dict:
            raise RuntimeError(f"{type(self).__name__}.get_loss() needs a forward pass in training mode "
                               f"(with batch_dict['gt_boxes']) first")
        cls_loss, tb_dict = self.get_cls_layer_loss()
        box_loss, tb_dict_box = self.get_box_reg_layer_loss()
        tb_dict.update(tb_dict_box)
        rpn_loss = cls_loss + box_loss
        tb_dict['rpn_loss'] = rpn_loss.item()
        return rpn_loss, tb_dict

    # -------------------------------------------------------------------------------------- decoding
    def generate_predicted_boxes(self, batch_size: int, cls_preds, box_preds,
                                 dir_cls_preds: Optional[torch.Tensor] = None):
        """cls_preds (B, H, W, A*K), box_preds (B, H, W, A*code), dir_cls_preds (B, H, W, A*bins)
        -> batch_cls_preds (B, N, K) logits, batch_box_preds (B, N, code) decoded boxes."""
        anchors = self._flat_anchors()
        num_anchors = anchors.shape[0]
        batch_anchors = anchors.view(1, -1, anchors.shape[-1]).repeat(batch_size, 1, 1)
        batch_cls_preds = cls_preds if isinstance(cls_preds, list) \
            else cls_preds.view(batch_size, num_anchors, -1).float()
        batch_box_preds = torch.cat(box_preds, dim=1) if isinstance(box_preds, list) else box_preds
        batch_box_preds = batch_box_preds.reshape(batch_size, num_anchors, -1)
        batch_box_preds = self.box_coder.decode_torch(batch_box_preds, batch_anchors)

        if dir_cls_preds is not None:
            dir_offset = self.model_cfg.DIR_OFFSET
            dir_limit_offset = self.model_cfg.DIR_LIMIT_OFFSET
            dir_cls_preds = torch.cat(dir_cls_preds, dim=1) if isinstance(dir_cls_preds, list) else dir_cls_preds
            dir_labels = torch.max(dir_cls_preds.reshape(batch_size, num_anchors, -1), dim=-1)[1]
            period = (2 * np.pi / self.model_cfg.NUM_DIR_BINS)
            dir_rot = common_utils.limit_period(batch_box_preds[..., 6] - dir_offset, dir_limit_offset, period)
            batch_box_preds[..., 6] = dir_rot + dir_offset + period * dir_labels.to(batch_box_preds.dtype)

        if isinstance(self.box_coder, box_coder_utils.PreviousResidualDecoder):
            batch_box_preds[..., 6] = common_utils.limit_period(
                -(batch_box_preds[..., 6] + np.pi / 2), offset=0.5, period=np.pi * 2
            )
        return batch_cls_preds, batch_box_preds

    def forward(self, data_dict: dict) -> dict:
        raise TypeError(f"{type(self).__name__} must define forward(data_dict); AnchorHeadTemplate is a base class")
