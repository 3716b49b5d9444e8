"""SECOND's dense head: three 1x1 convs (class, box, direction) over the BEV map (OpenPCDet's `AnchorHeadSingle`)."""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch.nn as nn

from .anchor_head_template import AnchorHeadTemplate


class AnchorHeadSingle(AnchorHeadTemplate):
    def __init__(self, model_cfg, input_channels: int, num_class: int, class_names: Sequence[str], grid_size,
                 point_cloud_range, predict_boxes_when_training=True, **kwargs):
        super().__init__(
            model_cfg=model_cfg, num_class=num_class, class_names=class_names, grid_size=grid_size,
            point_cloud_range=point_cloud_range, predict_boxes_when_training=predict_boxes_when_training
        )
        self.num_anchors_per_location = sum(self.num_anchors_per_location)
        self.conv_cls = nn.Conv2d(input_channels, self.num_anchors_per_location * self.num_class, kernel_size=1)
        self.conv_box = nn.Conv2d(input_channels, self.num_anchors_per_location * self.box_coder.code_size,
                                  kernel_size=1)
        if self.model_cfg.get('USE_DIRECTION_CLASSIFIER', None) is not None:
            self.conv_dir_cls = nn.Conv2d(input_channels, self.num_anchors_per_location * self.model_cfg.NUM_DIR_BINS,
                                          kernel_size=1)
        else:
            self.conv_dir_cls = None
        self.init_weights()

    def init_weights(self) -> None:
        pi = 0.01  # prior foreground probability
        nn.init.constant_(self.conv_cls.bias, -np.log((1 - pi) / pi))
        nn.init.normal_(self.conv_box.weight, mean=0, std=0.001)

    def forward(self, data_dict: dict) -> dict:
        """Reads `spatial_features_2d` (B, C, H, W); in training assigns targets from `gt_boxes`; in eval
        (or when boxes are needed for a second stage) writes `batch_cls_preds` (B, A, K) logits,
        `batch_box_preds` (B, A, 7) and `cls_preds_normalized = False`."""
        spatial_features_2d = data_dict['spatial_features_2d']
        cls_preds = self.conv_cls(spatial_features_2d).permute(0, 2, 3, 1).contiguous()  # (B, H, W, A*K)
        box_preds = self.conv_box(spatial_features_2d).permute(0, 2, 3, 1).contiguous()  # (B, H, W, A*7)
        self.forward_ret_dict['cls_preds'] = cls_preds
        self.forward_ret_dict['box_preds'] = box_preds

        dir_cls_preds = None
        if self.conv_dir_cls is not None:
            dir_cls_preds = self.conv_dir_cls(spatial_features_2d).permute(0, 2, 3, 1).contiguous()  # (B, H, W, A*2)
            self.forward_ret_dict['dir_cls_preds'] = dir_cls_preds

        if self.training:
            if 'gt_boxes' not in data_dict:
                raise KeyError("AnchorHeadSingle in training mode needs batch_dict['gt_boxes'] (B, M, 8)")
            self.forward_ret_dict.update(self.assign_targets(gt_boxes=data_dict['gt_boxes']))

        if not self.training or self.predict_boxes_when_training:
            batch_cls_preds, batch_box_preds = self.generate_predicted_boxes(
                batch_size=data_dict['batch_size'], cls_preds=cls_preds, box_preds=box_preds,
                dir_cls_preds=dir_cls_preds
            )
            data_dict['batch_cls_preds'] = batch_cls_preds
            data_dict['batch_box_preds'] = batch_box_preds
            data_dict['cls_preds_normalized'] = False
        return data_dict
