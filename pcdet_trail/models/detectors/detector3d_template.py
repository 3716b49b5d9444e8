"""`Detector3DTemplate`: builds the module chain from `MODEL` and loads OpenPCDet checkpoints."""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Callable, Dict, List, NamedTuple, Optional, Tuple, Union

import torch
import torch.nn as nn

from pcdet_trail.models import backbones_2d, backbones_3d, dense_heads, roi_heads
from pcdet_trail.models.backbones_2d import map_to_bev
from pcdet_trail.models.backbones_3d import pfe, vfe
from pcdet_trail.utils import checkpoint as checkpoint_io
from pcdet_trail.utils.registry import lookup

MODULE_TOPOLOGY = [
    "vfe", "backbone_3d", "map_to_bev_module", "pfe",
    "backbone_2d", "dense_head", "point_head", "roi_head",
]


class Detector3DTemplate(nn.Module):
    """Base of every detector: `module_list` in OpenPCDet's topology order, state_dict keys by module name."""

    def __init__(self, model_cfg, num_class: int, dataset):
        super().__init__()
        self.model_cfg = model_cfg
        self.num_class = num_class
        self.dataset = dataset
        self.class_names = dataset.class_names
        self.register_buffer("global_step", torch.LongTensor(1).zero_())
        self.module_topology = list(MODULE_TOPOLOGY)

    @property
    def mode(self) -> str:
        return "TRAIN" if self.training else "TEST"

    def update_global_step(self) -> None:
        self.global_step += 1

    # ----------------------------------------------------------------------------------------- building
    def build_networks(self) -> List[nn.Module]:
        encoder = self.dataset.point_feature_encoder
        model_info_dict = {
            "module_list": [],
            "num_rawpoint_features": encoder.num_point_features,
            "num_point_features": encoder.num_point_features,
            "grid_size": self.dataset.grid_size,
            "point_cloud_range": self.dataset.point_cloud_range,
            "voxel_size": self.dataset.voxel_size,
            "depth_downsample_factor": getattr(self.dataset, "depth_downsample_factor", None),
        }
        for module_name in self.module_topology:
            module, model_info_dict = getattr(self, f"build_{module_name}")(model_info_dict=model_info_dict)
            self.add_module(module_name, module)
        return model_info_dict["module_list"]

    def _cfg(self, key: str):
        return self.model_cfg.get(key, None)

    def _num_class_of(self, cfg) -> int:
        return self.num_class if not cfg.get("CLASS_AGNOSTIC", False) else 1

    def _build_module(self, module_name: str, model_info_dict: dict):
        """Build `module_name` from its cfg block as `MODULE_BUILDERS` says (None when the block is absent):
        look the cfg `NAME` up in the registry, construct with the keyword arguments the spec derives from
        `model_info_dict`, append it to `module_list` and record what it tells the modules after it."""
        spec = MODULE_BUILDERS[module_name]
        cfg = self._cfg(spec.cfg_key)
        if cfg is None:
            return None, model_info_dict
        module = lookup(spec.registry.__all__, cfg.NAME, f"MODEL.{spec.cfg_key}")(
            model_cfg=cfg, **spec.kwargs(self, cfg, model_info_dict))
        model_info_dict["module_list"].append(module)
        model_info_dict.update(spec.outputs(module))
        return module, model_info_dict

    def build_vfe(self, model_info_dict: dict):
        return self._build_module("vfe", model_info_dict)

    def build_backbone_3d(self, model_info_dict: dict):
        return self._build_module("backbone_3d", model_info_dict)

    def build_map_to_bev_module(self, model_info_dict: dict):
        return self._build_module("map_to_bev_module", model_info_dict)

    def build_pfe(self, model_info_dict: dict):
        return self._build_module("pfe", model_info_dict)

    def build_backbone_2d(self, model_info_dict: dict):
        return self._build_module("backbone_2d", model_info_dict)

    def build_dense_head(self, model_info_dict: dict):
        return self._build_module("dense_head", model_info_dict)

    def build_point_head(self, model_info_dict: dict):
        return self._build_module("point_head", model_info_dict)

    def build_roi_head(self, model_info_dict: dict):
        return self._build_module("roi_head", model_info_dict)

    # -------------------------------------------------------------------------------------- inference
    def forward(self, batch_dict: dict):
        raise TypeError(f"{type(self).__name__} must define forward(batch_dict); Detector3DTemplate is a base class")

    def post_processing(self, batch_dict: dict):
        from pcdet_trail.models.model_utils.post_processing import post_processing

        return post_processing(self, batch_dict)

    def fuse_for_inference(self) -> "Detector3DTemplate":
        """Fold each Conv/Linear + BatchNorm pair for inference and return the model (opt-in; test.py `--fuse`,
        demo.py by default). `state_dict()` is untouched: the parameters stay in their modules and the folded
        weights are recomputed after any load; in train mode the modules run unfolded. Undo with
        `pcdet_trail.models.model_utils.fusion.unfuse(model)`."""
        from pcdet_trail.models.model_utils import fusion

        fusion.fuse(self)
        return self

    @staticmethod
    def generate_recall_record(box_preds, recall_dict, batch_index, data_dict=None, thresh_list=None):
        from pcdet_trail.models.model_utils.post_processing import generate_recall_record

        return generate_recall_record(box_preds, recall_dict, batch_index, data_dict, thresh_list)

    # ---------------------------------------------------------------------------------------- loading
    # OpenPCDet's names and log lines; the logic (reading, spconv layouts, transfer rules) is
    # pcdet_trail.utils.checkpoint's.
    def load_params_from_file(self, filename: Union[str, Path], logger: Optional[logging.Logger] = None,
                              to_cpu: bool = False, pre_trained_path: Optional[Union[str, Path]] = None,
                              allow_numpy_scalars: bool = False) -> None:
        """Non-strict load of `model_state` (or a bare state_dict); logs every model key not updated."""
        checkpoint_io.load_params_from_file(self, filename, logger=logger, to_cpu=to_cpu,
                                            pre_trained_path=pre_trained_path,
                                            allow_numpy_scalars=allow_numpy_scalars)

    def load_params_with_optimizer(self, filename: Union[str, Path], to_cpu: bool = False, optimizer=None,
                                   logger: Optional[logging.Logger] = None,
                                   allow_numpy_scalars: bool = False) -> Tuple[int, int]:
        """Strict load of model and optimizer (resume); returns `(it, epoch)`."""
        return checkpoint_io.load_params_with_optimizer(self, filename, to_cpu=to_cpu, optimizer=optimizer,
                                                        logger=logger, allow_numpy_scalars=allow_numpy_scalars)


class ModuleSpec(NamedTuple):
    """How `Detector3DTemplate` builds one module of `MODULE_TOPOLOGY` (OpenPCDet's `build_<module>` methods
    of `pcdet/models/detectors/detector3d_template.py`, keyword for keyword; see docs/batch_dict.md)."""
    cfg_key: str  # the MODEL block, e.g. "VFE"
    registry: Any  # the package whose `__all__` maps the block's NAME to a class
    kwargs: Callable[[Any, Any, dict], dict]  # (detector, cfg block, model_info_dict) -> constructor keywords
    outputs: Callable[[nn.Module], dict]  # module -> model_info_dict entries it sets


def _point_head_input(cfg, info: dict) -> int:
    key = "num_point_features_before_fusion" if cfg.get("USE_POINT_FEATURES_BEFORE_FUSION", False) else \
        "num_point_features"
    return info[key]


MODULE_BUILDERS: Dict[str, ModuleSpec] = {
    "vfe": ModuleSpec("VFE", vfe, lambda det, cfg, info: dict(
        num_point_features=info["num_rawpoint_features"], point_cloud_range=info["point_cloud_range"],
        voxel_size=info["voxel_size"], grid_size=info["grid_size"],
        depth_downsample_factor=info["depth_downsample_factor"]),
        lambda m: {"num_point_features": m.get_output_feature_dim()}),
    "backbone_3d": ModuleSpec("BACKBONE_3D", backbones_3d, lambda det, cfg, info: dict(
        input_channels=info["num_point_features"], grid_size=info["grid_size"], voxel_size=info["voxel_size"],
        point_cloud_range=info["point_cloud_range"]),
        lambda m: {"num_point_features": m.num_point_features,
                   "backbone_channels": getattr(m, "backbone_channels", None)}),
    "map_to_bev_module": ModuleSpec("MAP_TO_BEV", map_to_bev, lambda det, cfg, info: dict(
        grid_size=info["grid_size"]),
        lambda m: {"num_bev_features": m.num_bev_features}),
    "pfe": ModuleSpec("PFE", pfe, lambda det, cfg, info: dict(
        voxel_size=info["voxel_size"], point_cloud_range=info["point_cloud_range"],
        num_bev_features=info.get("num_bev_features"), num_rawpoint_features=info["num_rawpoint_features"]),
        lambda m: {"num_point_features": m.num_point_features,
                   "num_point_features_before_fusion": m.num_point_features_before_fusion}),
    "backbone_2d": ModuleSpec("BACKBONE_2D", backbones_2d, lambda det, cfg, info: dict(
        input_channels=info.get("num_bev_features")),
        lambda m: {"num_bev_features": m.num_bev_features}),
    "dense_head": ModuleSpec("DENSE_HEAD", dense_heads, lambda det, cfg, info: dict(
        input_channels=info.get("num_bev_features", cfg.get("INPUT_FEATURES")), num_class=det._num_class_of(cfg),
        class_names=det.class_names, grid_size=info["grid_size"], point_cloud_range=info["point_cloud_range"],
        predict_boxes_when_training=det.model_cfg.get("ROI_HEAD", False), voxel_size=info.get("voxel_size", False)),
        lambda m: {}),
    "point_head": ModuleSpec("POINT_HEAD", dense_heads, lambda det, cfg, info: dict(
        input_channels=_point_head_input(cfg, info), num_class=det._num_class_of(cfg),
        predict_boxes_when_training=det.model_cfg.get("ROI_HEAD", False)),
        lambda m: {}),
    "roi_head": ModuleSpec("ROI_HEAD", roi_heads, lambda det, cfg, info: dict(
        input_channels=info["num_point_features"], backbone_channels=info.get("backbone_channels", None),
        point_cloud_range=info["point_cloud_range"], voxel_size=info["voxel_size"], num_class=det._num_class_of(cfg)),
        lambda m: {}),
}
