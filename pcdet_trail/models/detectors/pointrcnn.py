"""PointRCNN (Shi et al. 2019) as OpenPCDet builds it (`pcdet/models/detectors/point_rcnn.py`):
PointNet2MSG -> PointHeadBox (segmentation + a proposal per point) -> PointRCNNHead (RoI refinement)."""
from __future__ import annotations

from .two_stage_detector import TwoStageDetector


class PointRCNN(TwoStageDetector):
    """Training loss = point_head loss (point_loss_cls + point_loss_box) + roi_head loss (rcnn_loss_*);
    eval: the RoI head's boxes through the template's post_processing."""
