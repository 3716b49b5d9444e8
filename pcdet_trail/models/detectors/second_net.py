"""SECOND (Yan et al. 2018) as OpenPCDet builds it: MeanVFE -> sparse 3D backbone -> BEV -> AnchorHeadSingle."""
from __future__ import annotations

from .single_stage_detector import SingleStageDetector


class SECONDNet(SingleStageDetector):
    """Anchor-based predictions go through the template's post_processing (NMS as configured)."""
