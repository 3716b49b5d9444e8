"""Part-A2 (Shi et al. 2020, "From Points to Parts") as OpenPCDet builds it (`pcdet/models/detectors/PartA2_net.py`):
MeanVFE -> UNetV2 (sparse U-Net: BEV tensor + per-voxel features) -> HeightCompression -> BaseBEVBackbone ->
AnchorHeadSingle proposals -> PointIntraPartOffsetHead (segmentation + intra-object part locations) ->
PartA2FCHead (RoI-aware pooling, part aggregation, refinement).

The anchor-free variant (kitti_models/PartA2_free.yaml) is OpenPCDet's `PointRCNN` detector with these heads
and a UNetV2 without the BEV branch; no class of its own."""
from __future__ import annotations

from .two_stage_detector import TwoStageDetector


class PartA2Net(TwoStageDetector):
    """loss = loss_rpn (dense head) + loss_point (point head) + loss_rcnn (RoI head)."""
