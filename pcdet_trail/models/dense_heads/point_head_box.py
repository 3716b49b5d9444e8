"""`PointHeadBox` (OpenPCDet's `pcdet/models/dense_heads/point_head_box.py`): PointRCNN's first stage,
foreground segmentation plus one box proposal per point."""
from __future__ import annotations

from typing import Optional, Tuple

import torch

from .point_head_simple import check_target_inputs, enlarged_gt_boxes
from .point_head_template import PointHeadTemplate, build_point_box_coder


class PointHeadBox(PointHeadTemplate):
    """Class logits (`CLS_FC`) and box codes (`REG_FC`, `TARGET_CONFIG.BOX_CODER`) per point."""

    def __init__(self, num_class: int, input_channels: int, model_cfg, predict_boxes_when_training: bool = False,
                 **kwargs):
        super().__init__(model_cfg=model_cfg, num_class=num_class)
        self.predict_boxes_when_training = predict_boxes_when_training
        self.cls_layers = self.make_fc_layers(fc_cfg=self.model_cfg.CLS_FC, input_channels=input_channels,
                                              output_channels=num_class)
        self.box_coder = build_point_box_coder(self.model_cfg.TARGET_CONFIG)
        self.box_layers = self.make_fc_layers(fc_cfg=self.model_cfg.REG_FC, input_channels=input_channels,
                                              output_channels=self.box_coder.code_size)

    def assign_targets(self, input_dict: dict) -> dict:
        """point_cls_labels (N,) and point_box_labels (N, code_size) against batch_dict['gt_boxes']."""
        point_coords, gt_boxes = check_target_inputs(input_dict)
        extend = enlarged_gt_boxes(gt_boxes, self.model_cfg.TARGET_CONFIG.GT_EXTRA_WIDTH)
        return self.assign_stack_targets(points=point_coords, gt_boxes=gt_boxes, extend_gt_boxes=extend,
                                         set_ignore_flag=True, use_ball_constraint=False,
                                         ret_part_labels=False, ret_box_labels=True)

    def get_loss(self, tb_dict: Optional[dict] = None) -> Tuple[torch.Tensor, dict]:
        tb_dict = {} if tb_dict is None else tb_dict
        point_loss_cls, tb_dict_1 = self.get_cls_layer_loss()
        point_loss_box, tb_dict_2 = self.get_box_layer_loss()
        tb_dict.update(tb_dict_1)
        tb_dict.update(tb_dict_2)
        return point_loss_cls + point_loss_box, tb_dict

    def forward(self, batch_dict: dict) -> dict:
        """Adds point_cls_scores (N,); when predicting also batch_cls_preds (N, K), batch_box_preds (N, 7),
        batch_index (N,) and cls_preds_normalized=False."""
        if self.model_cfg.get('USE_POINT_FEATURES_BEFORE_FUSION', False):
            point_features = batch_dict['point_features_before_fusion']
        else:
            point_features = batch_dict['point_features']
        point_cls_preds = self.cls_layers(point_features)  # (N, num_class)
        point_box_preds = self.box_layers(point_features)  # (N, code_size)
        batch_dict['point_cls_scores'] = torch.sigmoid(point_cls_preds.max(dim=-1)[0])
        ret_dict = {'point_cls_preds': point_cls_preds, 'point_box_preds': point_box_preds}
        if self.training:
            targets_dict = self.assign_targets(batch_dict)
            ret_dict['point_cls_labels'] = targets_dict['point_cls_labels']
            ret_dict['point_box_labels'] = targets_dict['point_box_labels']
        if not self.training or self.predict_boxes_when_training:
            point_coords = batch_dict['point_coords']  # (N, 4)
            cls_preds, box_preds = self.generate_predicted_boxes(
                points=point_coords[:, 1:4], point_cls_preds=point_cls_preds, point_box_preds=point_box_preds)
            batch_dict['batch_cls_preds'] = cls_preds
            batch_dict['batch_box_preds'] = box_preds
            batch_dict['batch_index'] = point_coords[:, 0]
            batch_dict['cls_preds_normalized'] = False
        self.forward_ret_dict = ret_dict
        return batch_dict
