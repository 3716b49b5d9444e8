"""PV-RCNN (Shi et al. 2020) as OpenPCDet builds it (`pcdet/models/detectors/pv_rcnn.py`): MeanVFE ->
sparse 3D backbone -> BEV -> VoxelSetAbstraction keypoints -> 2D backbone -> AnchorHeadSingle proposals ->
PointHeadSimple keypoint weights -> PVRCNNHead refinement."""
from __future__ import annotations

from .two_stage_detector import TwoStageDetector


class PVRCNN(TwoStageDetector):
    """loss = loss_rpn (dense head) + loss_point (point head) + loss_rcnn (RoI head)."""
