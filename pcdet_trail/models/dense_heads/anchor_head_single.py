"""SECOND's dense head: three 1x1 convs (class, box, direction) over the BEV map (OpenPCDet's `AnchorHeadSingle`).

The three convs keep OpenPCDet's modules and state_dict keys, but run as one conv over their concatenated
weights: the BEV map is read once, and the backward forms one input gradient instead of three summed ones
(measured: 60 -> 37 ms per step fwd + bwd on SECOND's (2, 256, 100, 88) map at one thread). Each output
channel is the same dot product, so results equal the separate convs' to float32 rounding. A channels_last map
(the BEV backbone's layout under CPU bf16) is read as the (B*H*W, C) matrix it is in memory: one GEMM.
"""
from __future__ import annotations

from typing import List, Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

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

    def _head_convs(self) -> List[nn.Conv2d]:
        return [c for c in (self.conv_cls, self.conv_box, self.conv_dir_cls) if c is not None]

    def predict_maps(self, spatial_features_2d: torch.Tensor) -> List[torch.Tensor]:
        """(cls, box[, dir]) maps, each (B, H, W, A*c): the head's 1x1 convs as one conv, split by channels."""
        convs = self._head_convs()
        if any('forward' in vars(c) or c._forward_hooks or c._forward_pre_hooks for c in convs):
            return [c(spatial_features_2d).permute(0, 2, 3, 1).contiguous() for c in convs]  # as they are
        x = spatial_features_2d  # (B, C, H, W)
        weight = torch.cat([c.weight for c in convs]).to(x.dtype)  # (sum c_out, C, 1, 1)
        bias = torch.cat([c.bias for c in convs]).to(x.dtype)
        widths = [c.out_channels for c in convs]
        if x.dim() == 4 and not x.is_contiguous() and x.is_contiguous(memory_format=torch.channels_last):
            # a channels_last map (the BEV backbone's under CPU bf16) is a (B*H*W, C) matrix as it lies: one
            # GEMM, where ATen's 1x1 conv would take its slow path and zero-fill the input gradient
            b, c, h, w = x.shape
            rows = torch.addmm(bias, x.permute(0, 2, 3, 1).reshape(-1, c), weight.view(-1, c).t())  # (B*H*W, O)
            return [m.contiguous() for m in rows.view(b, h, w, -1).split(widths, dim=3)]
        fused = F.conv2d(x, weight, bias)
        return [m.permute(0, 2, 3, 1).contiguous() for m in fused.split(widths, dim=1)]

    def forward(self, data_dict: dict) -> dict:
        """Reads `spatial_features_2d` (B, C, H, W); in training assigns targets from `gt_boxes`; in eval
        (or when boxes are needed for a second stage) writes `batch_cls_preds` (B, A, K) logits,
        `batch_box_preds` (B, A, 7) and `cls_preds_normalized = False`."""
        spatial_features_2d = data_dict['spatial_features_2d']
        maps = self.predict_maps(spatial_features_2d)
        cls_preds, box_preds = maps[0], maps[1]  # (B, H, W, A*K), (B, H, W, A*7)
        self.forward_ret_dict['cls_preds'] = cls_preds
        self.forward_ret_dict['box_preds'] = box_preds

        dir_cls_preds = None
        if self.conv_dir_cls is not None:
            dir_cls_preds = maps[2]  # (B, H, W, A*2)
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
