"""Registry of MODEL.ROI_HEAD classes, keyed by the cfg `NAME` (OpenPCDet's `__all__` dict)."""
from pcdet_trail.utils.registry import make_register

from .partA2_head import PartA2FCHead
from .pointrcnn_head import PointRCNNHead
from .pvrcnn_head import PVRCNNHead
from .roi_head_template import RoIHeadTemplate
from .voxelrcnn_head import VoxelRCNNHead

__all__ = {
    'RoIHeadTemplate': RoIHeadTemplate,
    'PointRCNNHead': PointRCNNHead,
    'PVRCNNHead': PVRCNNHead,
    'VoxelRCNNHead': VoxelRCNNHead,
    'PartA2FCHead': PartA2FCHead,
}

register = make_register(__all__, "MODEL.ROI_HEAD")
