"""Shared machinery of the point-wise heads (OpenPCDet's `PointHeadTemplate`,
`pcdet/models/dense_heads/point_head_template.py`): FC stacks, point targets by points-in-boxes with an
ignore band between each gt box and its enlarged copy, and the focal / box / part losses."""
from __future__ import annotations

from typing import Dict, Optional, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from pcdet_trail.ops.roiaware_pool3d import roiaware_pool3d_utils
from pcdet_trail.utils import box_coder_utils, common_utils, loss_utils


def build_point_box_coder(target_cfg):
    """`TARGET_CONFIG.BOX_CODER` (a class of `box_coder_utils`) built with `BOX_CODER_CONFIG`."""
    name = target_cfg.get('BOX_CODER', None)
    if name is None or not hasattr(box_coder_utils, name):
        raise ValueError(f"POINT_HEAD.TARGET_CONFIG.BOX_CODER '{name}' is not a box coder of "
                         f"pcdet_trail.utils.box_coder_utils")
    return getattr(box_coder_utils, name)(**target_cfg.get('BOX_CODER_CONFIG', {}))


class _ElementwiseRegLoss(nn.Module):
    """`F.smooth_l1_loss` / `F.l1_loss` with OpenPCDet's (input, target, weights) call: (B, N, C) -> (B, N, C)."""

    def __init__(self, func):
        super().__init__()
        self.func = func

    def forward(self, input: torch.Tensor, target: torch.Tensor, weights: Optional[torch.Tensor] = None):
        loss = self.func(input, target, reduction='none')
        return loss if weights is None else loss * weights.unsqueeze(-1)


class PointHeadTemplate(nn.Module):
    def __init__(self, model_cfg, num_class: int):
        super().__init__()
        self.model_cfg = model_cfg
        self.num_class = num_class
        self.build_losses(self.model_cfg.LOSS_CONFIG)
        self.forward_ret_dict = None

    def build_losses(self, losses_cfg) -> None:
        """Focal classification loss (alpha 0.25, gamma 2) and `LOSS_REG` for the box codes."""
        self.add_module('cls_loss_func', loss_utils.SigmoidFocalClassificationLoss(alpha=0.25, gamma=2.0))
        reg_loss_type = losses_cfg.get('LOSS_REG', None)
        if reg_loss_type == 'WeightedSmoothL1Loss':
            self.reg_loss_func = loss_utils.WeightedSmoothL1Loss(
                code_weights=losses_cfg.LOSS_WEIGHTS.get('code_weights', None))
        elif reg_loss_type == 'l1':
            self.reg_loss_func = _ElementwiseRegLoss(F.l1_loss)
        else:  # 'smooth-l1' and OpenPCDet's default
            self.reg_loss_func = _ElementwiseRegLoss(F.smooth_l1_loss)

    @staticmethod
    def make_fc_layers(fc_cfg: Sequence[int], input_channels: int, output_channels: int) -> nn.Sequential:
        """[Linear(no bias) -> BN1d -> ReLU] per entry of `fc_cfg`, then Linear(bias) to `output_channels`."""
        layers, c_in = [], input_channels
        for width in fc_cfg:
            layers += [nn.Linear(c_in, width, bias=False), nn.BatchNorm1d(width), nn.ReLU()]
            c_in = width
        layers.append(nn.Linear(c_in, output_channels, bias=True))
        return nn.Sequential(*layers)

    # ------------------------------------------------------------------------------------------ targets
    def assign_stack_targets(self, points: torch.Tensor, gt_boxes: torch.Tensor,
                             extend_gt_boxes: Optional[torch.Tensor] = None, ret_box_labels: bool = False,
                             ret_part_labels: bool = False, set_ignore_flag: bool = True,
                             use_ball_constraint: bool = False, central_radius: float = 2.0
                             ) -> Dict[str, Optional[torch.Tensor]]:
        """points: (N, 4) [bs_idx, x, y, z]; gt_boxes, extend_gt_boxes: (B, M, 8) with the class last.

        Returns point_cls_labels (N,) long (0 background, -1 ignored, else the class or 1 when
        num_class == 1), point_box_labels (N, code_size) or None, point_part_labels (N, 3) or None.
        """
        if points.dim() != 2 or points.shape[1] != 4:
            raise ValueError(f"points: expected (N, 4) [bs_idx, x, y, z], got {tuple(points.shape)}")
        if gt_boxes.dim() != 3 or gt_boxes.shape[2] != 8:
            raise ValueError(f"gt_boxes: expected (B, M, 8), got {tuple(gt_boxes.shape)}")
        if set_ignore_flag == use_ball_constraint:
            raise ValueError("assign_stack_targets: choose exactly one of set_ignore_flag / use_ball_constraint")
        if set_ignore_flag and (extend_gt_boxes is None or extend_gt_boxes.shape != gt_boxes.shape):
            raise ValueError("assign_stack_targets: set_ignore_flag needs extend_gt_boxes shaped like gt_boxes")
        num_points = points.shape[0]
        cls_labels = points.new_zeros(num_points, dtype=torch.long)
        box_labels = gt_boxes.new_zeros((num_points, self.box_coder.code_size)) if ret_box_labels else None
        part_labels = gt_boxes.new_zeros((num_points, 3)) if ret_part_labels else None
        for k in range(gt_boxes.shape[0]):
            bs_mask = points[:, 0] == k  # (N,)
            xyz = points[bs_mask][:, 1:4]  # (n, 3)
            box_idx = self._box_index(xyz, gt_boxes[k])  # (n,) -1 for none
            fg_flag = box_idx >= 0
            labels = cls_labels.new_zeros(xyz.shape[0])
            if set_ignore_flag:
                in_extended = self._box_index(xyz, extend_gt_boxes[k]) >= 0
                labels[fg_flag ^ in_extended] = -1
            else:
                centers = gt_boxes[k][box_idx.clamp(min=0)]  # (n, 8)
                centers = centers[:, 0:3] + F.pad(centers[:, 5:6] / 2, (2, 0))
                fg_flag = fg_flag & ((centers - xyz).norm(dim=1) < central_radius)
            fg_boxes = gt_boxes[k][box_idx[fg_flag]]  # (n_fg, 8)
            labels[fg_flag] = 1 if self.num_class == 1 else fg_boxes[:, -1].long()
            cls_labels[bs_mask] = labels
            if ret_box_labels and fg_boxes.shape[0] > 0:
                box_labels[bs_mask] = self._scatter_rows(fg_flag, self.box_coder.encode_torch(
                    gt_boxes=fg_boxes[:, :-1], points=xyz[fg_flag], gt_classes=fg_boxes[:, -1].long()))
            if ret_part_labels:
                part_labels[bs_mask] = self._scatter_rows(fg_flag, self._part_offsets(xyz[fg_flag], fg_boxes))
        return {'point_cls_labels': cls_labels, 'point_box_labels': box_labels, 'point_part_labels': part_labels}

    @staticmethod
    def _box_index(xyz: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        """(n, 3) points, (M, 7+) boxes -> (n,) long index of the first box holding each point, -1 for none."""
        return roiaware_pool3d_utils.points_in_boxes_gpu(
            xyz.unsqueeze(0), boxes[None, :, 0:7].contiguous()).long().squeeze(0)

    @staticmethod
    def _scatter_rows(mask: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """Rows (n_true, C) placed at the True entries of mask (n,), zeros elsewhere -> (n, C)."""
        out = rows.new_zeros((mask.shape[0], rows.shape[1]))
        out[mask] = rows
        return out

    @staticmethod
    def _part_offsets(xyz: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        """Intra-object part location in [0, 1]^3 of points (n, 3) in their boxes (n, 8) -> (n, 3)."""
        local = common_utils.rotate_points_along_z((xyz - boxes[:, 0:3]).view(-1, 1, 3), -boxes[:, 6]).view(-1, 3)
        return local / boxes[:, 3:6] + 0.5

    # ------------------------------------------------------------------------------------------- losses
    def _loss_weight(self, key: str) -> float:
        weights = self.model_cfg.LOSS_CONFIG.LOSS_WEIGHTS
        if key not in weights:
            raise KeyError(f"POINT_HEAD.LOSS_CONFIG.LOSS_WEIGHTS needs '{key}'")
        return weights[key]

    def get_cls_layer_loss(self, tb_dict: Optional[dict] = None) -> Tuple[torch.Tensor, dict]:
        """Focal loss over all non-ignored points, normalised by the number of foreground points."""
        labels = self.forward_ret_dict['point_cls_labels'].view(-1)  # (N,)
        preds = self.forward_ret_dict['point_cls_preds'].view(-1, self.num_class)  # (N, K)
        positives = labels > 0
        pos_normalizer = positives.sum(dim=0).float()
        cls_weights = ((labels == 0).float() + positives.float()) / torch.clamp(pos_normalizer, min=1.0)
        one_hot = preds.new_zeros(labels.shape[0], self.num_class + 1)
        one_hot.scatter_(-1, (labels * (labels >= 0).long()).unsqueeze(-1), 1.0)
        loss = self.cls_loss_func(preds, one_hot[:, 1:], weights=cls_weights).sum()
        loss = loss * self._loss_weight('point_cls_weight')
        tb_dict = {} if tb_dict is None else tb_dict
        tb_dict.update({'point_loss_cls': loss.item(), 'point_pos_num': pos_normalizer.item()})
        return loss, tb_dict

    def get_part_layer_loss(self, tb_dict: Optional[dict] = None) -> Tuple[torch.Tensor, dict]:
        """Binary cross entropy of the sigmoid part offsets on foreground points."""
        pos_mask = self.forward_ret_dict['point_cls_labels'] > 0
        pos_normalizer = max(1, int(pos_mask.sum().item()))
        bce = F.binary_cross_entropy(torch.sigmoid(self.forward_ret_dict['point_part_preds']),
                                     self.forward_ret_dict['point_part_labels'], reduction='none')  # (N, 3)
        loss = (bce.sum(dim=-1) * pos_mask.float()).sum() / (3 * pos_normalizer)
        loss = loss * self._loss_weight('point_part_weight')
        tb_dict = {} if tb_dict is None else tb_dict
        tb_dict.update({'point_loss_part': loss.item()})
        return loss, tb_dict

    def get_box_layer_loss(self, tb_dict: Optional[dict] = None) -> Tuple[torch.Tensor, dict]:
        """`reg_loss_func` on the box codes of foreground points, normalised by their number."""
        pos_mask = self.forward_ret_dict['point_cls_labels'] > 0  # (N,)
        reg_weights = pos_mask.float() / torch.clamp(pos_mask.sum().float(), min=1.0)
        loss = self.reg_loss_func(self.forward_ret_dict['point_box_preds'][None, ...],
                                  self.forward_ret_dict['point_box_labels'][None, ...],
                                  weights=reg_weights[None, ...]).sum()
        loss = loss * self._loss_weight('point_box_weight')
        tb_dict = {} if tb_dict is None else tb_dict
        tb_dict.update({'point_loss_box': loss.item()})
        return loss, tb_dict

    # ------------------------------------------------------------------------------------- predictions
    def generate_predicted_boxes(self, points: torch.Tensor, point_cls_preds: torch.Tensor,
                                 point_box_preds: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """points (N, 3), cls logits (N, K), box codes (N, code_size) -> (logits (N, K), boxes (N, 7+))."""
        pred_classes = point_cls_preds.max(dim=-1)[1]  # (N,) 0-based
        return point_cls_preds, self.box_coder.decode_torch(point_box_preds, points, pred_classes + 1)

    def forward(self, batch_dict: dict) -> dict:
        raise TypeError(f"{type(self).__name__} must define forward(batch_dict); PointHeadTemplate is a base class")
