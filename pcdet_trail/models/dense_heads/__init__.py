"""Registry of MODEL.DENSE_HEAD classes, keyed by the cfg `NAME` (OpenPCDet's `__all__` dict)."""
from pcdet_trail.utils.registry import make_register

from .anchor_head_single import AnchorHeadSingle
from .anchor_head_template import AnchorHeadTemplate
from .center_head import CenterHead
from .point_head_box import PointHeadBox
from .point_head_simple import PointHeadSimple
from .point_head_template import PointHeadTemplate
from .point_intra_part_head import PointIntraPartOffsetHead

__all__ = {
    'AnchorHeadTemplate': AnchorHeadTemplate,
    'AnchorHeadSingle': AnchorHeadSingle,
    'CenterHead': CenterHead,
    'PointHeadTemplate': PointHeadTemplate,
    'PointHeadSimple': PointHeadSimple,
    'PointHeadBox': PointHeadBox,
    'PointIntraPartOffsetHead': PointIntraPartOffsetHead,
}

register = make_register(__all__, "MODEL.DENSE_HEAD")
