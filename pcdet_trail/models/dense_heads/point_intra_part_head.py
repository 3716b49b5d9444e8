"""`PointIntraPartOffsetHead` (OpenPCDet's `pcdet/models/dense_heads/point_intra_part_head.py`): Part-A2's
point-wise first stage, foreground segmentation plus each point's intra-object part location, i.e. where in
its gt box it lies, in [0, 1]^3 of the box frame; with `TARGET_CONFIG.BOX_CODER` (PartA2_free) also one box
proposal per point, as PointHeadBox."""
from __future__ import annotations

from typing import Optional, Tuple

import torch

from .point_head_simple import check_target_inputs, enlarged_gt_boxes
from .point_head_template import PointHeadTemplate, build_point_box_coder


class PointIntraPartOffsetHead(PointHeadTemplate):
    """Class logits (`CLS_FC`), part logits (`PART_FC`, 3 per point) and optional box codes (`REG_FC`)."""

    def __init__(self, num_class: int, input_channels: int, model_cfg, predict_boxes_when_training: bool = False,
                 **kwargs):
        super().__init__(model_cfg=model_cfg, num_class=num_class)
        self.predict_boxes_when_training = predict_boxes_when_training
        self.cls_layers = self.make_fc_layers(fc_cfg=self.model_cfg.CLS_FC, input_channels=input_channels,
                                              output_channels=num_class)
        self.part_reg_layers = self.make_fc_layers(fc_cfg=self.model_cfg.PART_FC, input_channels=input_channels,
                                                   output_channels=3)
        target_cfg = self.model_cfg.TARGET_CONFIG
        if target_cfg.get('BOX_CODER', None) is not None:
            self.box_coder = build_point_box_coder(target_cfg)
            self.box_layers = self.make_fc_layers(fc_cfg=self.model_cfg.REG_FC, input_channels=input_channels,
                                                  output_channels=self.box_coder.code_size)
        else:
            self.box_layers = None

    def assign_targets(self, input_dict: dict) -> dict:
        """point_cls_labels (N,), point_part_labels (N, 3) and, with box layers, point_box_labels (N, code)."""
        point_coords, gt_boxes = check_target_inputs(input_dict)
        extend = enlarged_gt_boxes(gt_boxes, self.model_cfg.TARGET_CONFIG.GT_EXTRA_WIDTH)
        return self.assign_stack_targets(points=point_coords, gt_boxes=gt_boxes, extend_gt_boxes=extend,
                                         set_ignore_flag=True, use_ball_constraint=False, ret_part_labels=True,
                                         ret_box_labels=self.box_layers is not None)

    def get_loss(self, tb_dict: Optional[dict] = None) -> Tuple[torch.Tensor, dict]:
        """point_loss_cls + point_loss_part (+ point_loss_box with box layers)."""
        tb_dict = {} if tb_dict is None else tb_dict
        point_loss_cls, tb_dict = self.get_cls_layer_loss(tb_dict)
        point_loss_part, tb_dict = self.get_part_layer_loss(tb_dict)
        point_loss = point_loss_cls + point_loss_part
        if self.box_layers is not None:
            point_loss_box, tb_dict = self.get_box_layer_loss(tb_dict)
            point_loss = point_loss + point_loss_box
        return point_loss, tb_dict

    def forward(self, batch_dict: dict) -> dict:
        """Reads point_features (N, C) and point_coords (N, 4); adds point_cls_scores (N,) (max sigmoid over
        classes), point_part_offset (N, 3) (sigmoid) and, when predicting boxes, batch_cls_preds (N, K),
        batch_box_preds (N, 7), batch_index (N,) and cls_preds_normalized=False."""
        point_features = batch_dict['point_features']
        point_cls_preds = self.cls_layers(point_features)  # (N, num_class)
        point_part_preds = self.part_reg_layers(point_features)  # (N, 3)
        ret_dict = {'point_cls_preds': point_cls_preds, 'point_part_preds': point_part_preds}
        if self.box_layers is not None:
            ret_dict['point_box_preds'] = self.box_layers(point_features)  # (N, code_size)

        batch_dict['point_cls_scores'] = torch.sigmoid(point_cls_preds).max(dim=-1)[0]
        batch_dict['point_part_offset'] = torch.sigmoid(point_part_preds)
        if self.training:
            targets_dict = self.assign_targets(batch_dict)
            for key in ('point_cls_labels', 'point_part_labels', 'point_box_labels'):
                ret_dict[key] = targets_dict.get(key)

        if self.box_layers is not None and (not self.training or self.predict_boxes_when_training):
            point_coords = batch_dict['point_coords']  # (N, 4)
            cls_preds, box_preds = self.generate_predicted_boxes(
                points=point_coords[:, 1:4], point_cls_preds=point_cls_preds,
                point_box_preds=ret_dict['point_box_preds'])
            batch_dict['batch_cls_preds'] = cls_preds
            batch_dict['batch_box_preds'] = box_preds
            batch_dict['batch_index'] = point_coords[:, 0]
            batch_dict['cls_preds_normalized'] = False
        self.forward_ret_dict = ret_dict
        return batch_dict
