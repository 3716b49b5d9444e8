"""Voxel R-CNN (Deng et al. 2021) as OpenPCDet builds it (`pcdet/models/detectors/voxel_rcnn.py`): MeanVFE (or
DynMeanVFE) -> sparse 3D backbone -> BEV -> 2D backbone -> AnchorHeadSingle or CenterHead proposals ->
VoxelRCNNHead refinement on the multi-scale sparse features."""
from __future__ import annotations

from .two_stage_detector import TwoStageDetector


class VoxelRCNN(TwoStageDetector):
    """loss = loss_rpn (dense head) + loss_rcnn (RoI head) (+ the 3D backbone's, when it has one)."""
