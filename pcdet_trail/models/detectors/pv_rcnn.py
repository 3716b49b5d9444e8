"""PV-RCNN (Shi et al. 2020) as OpenPCDet builds it (`pcdet/models/detectors/pv_rcnn.py`): MeanVFE ->
sparse 3D backbone -> BEV -> VoxelSetAbstraction keypoints -> 2D backbone -> AnchorHeadSingle proposals ->
PointHeadSimple keypoint weights -> PVRCNNHead refinement.

With a CenterHead first stage (`waymo_models/pv_rcnn_with_centerhead_rpn.yaml`, the two-stage CenterPoint) the
chain is the same: the head is built with `predict_boxes_when_training` (a ROI_HEAD is configured), so in
training and eval it writes its NMS'd boxes as `rois` / `roi_scores` / `roi_labels` and the RoI head's
`proposal_layer` keeps them; its loss (`CenterHead.get_loss()`, no tb_dict argument) is the first one summed."""
from __future__ import annotations

from .two_stage_detector import TwoStageDetector


class PVRCNN(TwoStageDetector):
    """loss = loss_rpn (dense head) + loss_point (point head) + loss_rcnn (RoI head)."""
