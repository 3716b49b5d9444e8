"""`PointHeadSimple` (OpenPCDet's `pcdet/models/dense_heads/point_head_simple.py`): point-wise foreground
segmentation, used by PV-RCNN to weight its keypoints."""
from __future__ import annotations

from typing import Optional, Tuple

import torch

from pcdet_trail.utils import box_utils
from .point_head_template import PointHeadTemplate


def enlarged_gt_boxes(gt_boxes: torch.Tensor, extra_width) -> torch.Tensor:
    """(B, M, 8) gt boxes with dx, dy, dz grown by `TARGET_CONFIG.GT_EXTRA_WIDTH` -> (B, M, 8)."""
    flat = gt_boxes.view(-1, gt_boxes.shape[-1])
    return box_utils.enlarge_box3d(flat, extra_width=extra_width).view(gt_boxes.shape)


def check_target_inputs(input_dict: dict) -> Tuple[torch.Tensor, torch.Tensor]:
    """(point_coords (N, 4), gt_boxes (B, M, 8)) from the batch, with clear errors when absent/misshapen."""
    if 'gt_boxes' not in input_dict:
        raise KeyError("point head targets need batch_dict['gt_boxes'] (B, M, 8) in training mode")
    point_coords, gt_boxes = input_dict['point_coords'], input_dict['gt_boxes']
    if gt_boxes.dim() != 3:
        raise ValueError(f"gt_boxes: expected (B, M, 8), got {tuple(gt_boxes.shape)}")
    if point_coords.dim() != 2:
        raise ValueError(f"point_coords: expected (N, 4) [bs_idx, x, y, z], got {tuple(point_coords.shape)}")
    return point_coords, gt_boxes


class PointHeadSimple(PointHeadTemplate):
    """Foreground logits per point (`CLS_FC`); loss: the template's focal loss only."""

    def __init__(self, num_class: int, input_channels: int, model_cfg, **kwargs):
        super().__init__(model_cfg=model_cfg, num_class=num_class)
        self.cls_layers = self.make_fc_layers(fc_cfg=self.model_cfg.CLS_FC, input_channels=input_channels,
                                              output_channels=num_class)

    def assign_targets(self, input_dict: dict) -> dict:
        """point_cls_labels (N,) for batch_dict['point_coords'] against batch_dict['gt_boxes']."""
        point_coords, gt_boxes = check_target_inputs(input_dict)
        extend = enlarged_gt_boxes(gt_boxes, self.model_cfg.TARGET_CONFIG.GT_EXTRA_WIDTH)
        return self.assign_stack_targets(points=point_coords, gt_boxes=gt_boxes, extend_gt_boxes=extend,
                                         set_ignore_flag=True, use_ball_constraint=False, ret_part_labels=False)

    def get_loss(self, tb_dict: Optional[dict] = None) -> Tuple[torch.Tensor, dict]:
        tb_dict = {} if tb_dict is None else tb_dict
        point_loss_cls, tb_dict_1 = self.get_cls_layer_loss()
        tb_dict.update(tb_dict_1)
        return point_loss_cls, tb_dict

    def forward(self, batch_dict: dict) -> dict:
        """Adds point_cls_scores (N,) = max sigmoid over classes of point_features (N, C)."""
        if self.model_cfg.get('USE_POINT_FEATURES_BEFORE_FUSION', False):
            point_features = batch_dict['point_features_before_fusion']
        else:
            point_features = batch_dict['point_features']
        point_cls_preds = self.cls_layers(point_features)  # (N, num_class)
        ret_dict = {'point_cls_preds': point_cls_preds}
        batch_dict['point_cls_scores'] = torch.sigmoid(point_cls_preds).max(dim=-1)[0]
        if self.training:
            ret_dict['point_cls_labels'] = self.assign_targets(batch_dict)['point_cls_labels']
        self.forward_ret_dict = ret_dict
        return batch_dict
