"""Detector registry (OpenPCDet's `__all__` dict of `MODEL.NAME` -> class) and `build_detector`."""
from pcdet_trail.models.detectors.centerpoint import CenterPoint
from pcdet_trail.models.detectors.depth_contrast import DepthContrastPretrain
from pcdet_trail.models.detectors.detector3d_template import Detector3DTemplate
from pcdet_trail.models.detectors.occupancy_mae import OccupancyMAEPretrain
from pcdet_trail.models.detectors.PartA2_net import PartA2Net
from pcdet_trail.models.detectors.point_contrast import PointContrastPretrain
from pcdet_trail.models.detectors.pointrcnn import PointRCNN
from pcdet_trail.models.detectors.pv_rcnn import PVRCNN
from pcdet_trail.models.detectors.second_net import SECONDNet
from pcdet_trail.models.detectors.trail_pretrain import TrailPretrain
from pcdet_trail.models.detectors.voxel_rcnn import VoxelRCNN
from pcdet_trail.utils.errors import ConfigError
from pcdet_trail.utils.registry import lookup, make_register

__all__ = {
    "Detector3DTemplate": Detector3DTemplate,
    "SECONDNet": SECONDNet,
    "CenterPoint": CenterPoint,
    "PointRCNN": PointRCNN,
    "PVRCNN": PVRCNN,
    "PartA2Net": PartA2Net,
    "TrailPretrain": TrailPretrain,
    "OccupancyMAEPretrain": OccupancyMAEPretrain,
    "PointContrastPretrain": PointContrastPretrain,
    "DepthContrastPretrain": DepthContrastPretrain,
    "VoxelRCNN": VoxelRCNN,
}

register = make_register(__all__, "MODEL")


def build_detector(model_cfg, num_class: int, dataset):
    """`__all__[model_cfg.NAME](model_cfg=..., num_class=..., dataset=...)`, with a clear unknown-name error."""
    if "NAME" not in model_cfg:
        raise ConfigError("MODEL.NAME is missing from the cfg")
    return lookup(__all__, model_cfg.NAME, "MODEL")(model_cfg=model_cfg, num_class=num_class, dataset=dataset)
