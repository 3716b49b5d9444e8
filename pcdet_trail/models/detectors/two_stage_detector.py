"""The two-stage chain shared by PointRCNN and PVRCNN: run `module_list`, then the summed head losses or
the RoI head's predictions through post-processing (OpenPCDet's `pcdet/models/detectors/pv_rcnn.py` and
`point_rcnn.py` differ only in which heads they have)."""
from __future__ import annotations

from typing import Tuple

import torch

from .single_stage_detector import SingleStageDetector

LOSS_HEADS = ('dense_head', 'point_head', 'roi_head')


class TwoStageDetector(SingleStageDetector):
    """First stage (dense head and/or point head) -> RoI head; the loss sums every head that is built,
    plus `backbone_3d.get_loss` when the backbone has one."""

    def get_training_loss(self) -> Tuple[torch.Tensor, dict, dict]:
        tb_dict: dict = {}
        loss = 0
        for name in LOSS_HEADS:
            head = getattr(self, name, None)
            if head is None:
                continue
            head_loss, tb_dict = head.get_loss() if not tb_dict else head.get_loss(tb_dict)
            loss = loss + head_loss
        if hasattr(self.backbone_3d, 'get_loss'):
            backbone_loss, tb_dict = self.backbone_3d.get_loss(tb_dict)
            loss = loss + backbone_loss
        if not torch.is_tensor(loss):
            raise RuntimeError(f"{type(self).__name__} has none of {', '.join(LOSS_HEADS)}; nothing to train")
        return loss, tb_dict, {}
