"""Registry of MODEL.ROI_HEAD classes, keyed by the cfg `NAME` (OpenPCDet's `__all__` dict)."""
from pcdet_trail.utils.registry import make_register

from .pointrcnn_head import PointRCNNHead
from .pvrcnn_head import PVRCNNHead
from .roi_head_template import RoIHeadTemplate

__all__ = {
    'RoIHeadTemplate': RoIHeadTemplate,
    'PointRCNNHead': PointRCNNHead,
    'PVRCNNHead': PVRCNNHead,
}

register = make_register(__all__, "MODEL.ROI_HEAD")
