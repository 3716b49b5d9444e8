"""Registry of MODEL.DENSE_HEAD classes, keyed by the cfg `NAME` (OpenPCDet's `__all__` dict)."""
from pcdet_trail.utils.registry import make_register

from .anchor_head_single import AnchorHeadSingle
from .anchor_head_template import AnchorHeadTemplate
from .center_head import CenterHead

__all__ = {
    'AnchorHeadTemplate': AnchorHeadTemplate,
    'AnchorHeadSingle': AnchorHeadSingle,
    'CenterHead': CenterHead,
}

register = make_register(__all__, "MODEL.DENSE_HEAD")
