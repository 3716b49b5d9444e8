"""`Detector3DTemplate`: builds the module chain from `MODEL` and loads OpenPCDet checkpoints."""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Union

import torch
import torch.nn as nn

from pcdet_trail.models import backbones_2d, backbones_3d, dense_heads, roi_heads
from pcdet_trail.models.backbones_2d import map_to_bev
from pcdet_trail.models.backbones_3d import pfe, vfe
from pcdet_trail.utils.checkpoint import CheckpointError, load_checkpoint
from pcdet_trail.utils.registry import lookup

MODULE_TOPOLOGY = [
    "vfe", "backbone_3d", "map_to_bev_module", "pfe",
    "backbone_2d", "dense_head", "point_head", "roi_head",
]


def find_sparse_conv_weight_keys(model: nn.Module) -> set:
    """`<prefix>.weight` of every sparse convolution (their layout changed across spconv versions)."""
    from pcdet_trail.ops.spconv import SparseConvolution

    return {f"{name}.weight" for name, module in model.named_modules() if isinstance(module, SparseConvolution)}


def convert_spconv_weight(value: torch.Tensor, target_shape: torch.Size) -> torch.Tensor:
    """spconv 1.x `[kD,kH,kW,in,out]` or 2.0/2.1 `[kD,kH,kW,out,in]` -> `[out,kD,kH,kW,in]` (OpenPCDet's rule)."""
    if value.dim() == 5 and value.shape != target_shape:
        swapped = value.transpose(-1, -2)  # 1.x -> 2.0/2.1 layout
        if swapped.shape == target_shape:
            return swapped.contiguous()
        permuted = value.permute(4, 0, 1, 2, 3)  # 1.x -> >= 2.2 layout
        if permuted.shape == target_shape:
            return permuted.contiguous()
        native = value.permute(3, 0, 1, 2, 4)  # 2.0/2.1 native -> >= 2.2 layout
        if native.shape == target_shape:
            return native.contiguous()
    return value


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

    def build_vfe(self, model_info_dict: dict):
        cfg = self._cfg("VFE")
        if cfg is None:
            return None, model_info_dict
        module = lookup(vfe.__all__, cfg.NAME, "MODEL.VFE")(
            model_cfg=cfg,
            num_point_features=model_info_dict["num_rawpoint_features"],
            point_cloud_range=model_info_dict["point_cloud_range"],
            voxel_size=model_info_dict["voxel_size"],
            grid_size=model_info_dict["grid_size"],
            depth_downsample_factor=model_info_dict["depth_downsample_factor"],
        )
        model_info_dict["num_point_features"] = module.get_output_feature_dim()
        model_info_dict["module_list"].append(module)
        return module, model_info_dict

    def build_backbone_3d(self, model_info_dict: dict):
        cfg = self._cfg("BACKBONE_3D")
        if cfg is None:
            return None, model_info_dict
        module = lookup(backbones_3d.__all__, cfg.NAME, "MODEL.BACKBONE_3D")(
            model_cfg=cfg,
            input_channels=model_info_dict["num_point_features"],
            grid_size=model_info_dict["grid_size"],
            voxel_size=model_info_dict["voxel_size"],
            point_cloud_range=model_info_dict["point_cloud_range"],
        )
        model_info_dict["module_list"].append(module)
        model_info_dict["num_point_features"] = module.num_point_features
        model_info_dict["backbone_channels"] = getattr(module, "backbone_channels", None)
        return module, model_info_dict

    def build_map_to_bev_module(self, model_info_dict: dict):
        cfg = self._cfg("MAP_TO_BEV")
        if cfg is None:
            return None, model_info_dict
        module = lookup(map_to_bev.__all__, cfg.NAME, "MODEL.MAP_TO_BEV")(
            model_cfg=cfg, grid_size=model_info_dict["grid_size"]
        )
        model_info_dict["module_list"].append(module)
        model_info_dict["num_bev_features"] = module.num_bev_features
        return module, model_info_dict

    def build_pfe(self, model_info_dict: dict):
        cfg = self._cfg("PFE")
        if cfg is None:
            return None, model_info_dict
        module = lookup(pfe.__all__, cfg.NAME, "MODEL.PFE")(
            model_cfg=cfg,
            voxel_size=model_info_dict["voxel_size"],
            point_cloud_range=model_info_dict["point_cloud_range"],
            num_bev_features=model_info_dict.get("num_bev_features"),
            num_rawpoint_features=model_info_dict["num_rawpoint_features"],
        )
        model_info_dict["module_list"].append(module)
        model_info_dict["num_point_features"] = module.num_point_features
        model_info_dict["num_point_features_before_fusion"] = module.num_point_features_before_fusion
        return module, model_info_dict

    def build_backbone_2d(self, model_info_dict: dict):
        cfg = self._cfg("BACKBONE_2D")
        if cfg is None:
            return None, model_info_dict
        module = lookup(backbones_2d.__all__, cfg.NAME, "MODEL.BACKBONE_2D")(
            model_cfg=cfg, input_channels=model_info_dict.get("num_bev_features")
        )
        model_info_dict["module_list"].append(module)
        model_info_dict["num_bev_features"] = module.num_bev_features
        return module, model_info_dict

    def build_dense_head(self, model_info_dict: dict):
        cfg = self._cfg("DENSE_HEAD")
        if cfg is None:
            return None, model_info_dict
        module = lookup(dense_heads.__all__, cfg.NAME, "MODEL.DENSE_HEAD")(
            model_cfg=cfg,
            input_channels=model_info_dict.get("num_bev_features", cfg.get("INPUT_FEATURES")),
            num_class=self.num_class if not cfg.get("CLASS_AGNOSTIC", False) else 1,
            class_names=self.class_names,
            grid_size=model_info_dict["grid_size"],
            point_cloud_range=model_info_dict["point_cloud_range"],
            predict_boxes_when_training=self.model_cfg.get("ROI_HEAD", False),
            voxel_size=model_info_dict.get("voxel_size", False),
        )
        model_info_dict["module_list"].append(module)
        return module, model_info_dict

    def build_point_head(self, model_info_dict: dict):
        cfg = self._cfg("POINT_HEAD")
        if cfg is None:
            return None, model_info_dict
        if cfg.get("USE_POINT_FEATURES_BEFORE_FUSION", False):
            num_point_features = model_info_dict["num_point_features_before_fusion"]
        else:
            num_point_features = model_info_dict["num_point_features"]
        module = lookup(dense_heads.__all__, cfg.NAME, "MODEL.POINT_HEAD")(
            model_cfg=cfg,
            input_channels=num_point_features,
            num_class=self.num_class if not cfg.get("CLASS_AGNOSTIC", False) else 1,
            predict_boxes_when_training=self.model_cfg.get("ROI_HEAD", False),
        )
        model_info_dict["module_list"].append(module)
        return module, model_info_dict

    def build_roi_head(self, model_info_dict: dict):
        cfg = self._cfg("ROI_HEAD")
        if cfg is None:
            return None, model_info_dict
        module = lookup(roi_heads.__all__, cfg.NAME, "MODEL.ROI_HEAD")(
            model_cfg=cfg,
            input_channels=model_info_dict["num_point_features"],
            backbone_channels=model_info_dict.get("backbone_channels", None),
            point_cloud_range=model_info_dict["point_cloud_range"],
            voxel_size=model_info_dict["voxel_size"],
            num_class=self.num_class if not cfg.get("CLASS_AGNOSTIC", False) else 1,
        )
        model_info_dict["module_list"].append(module)
        return module, model_info_dict

    # -------------------------------------------------------------------------------------- inference
    def forward(self, batch_dict: dict):
        raise TypeError(f"{type(self).__name__} must define forward(batch_dict); Detector3DTemplate is a base class")

    def post_processing(self, batch_dict: dict):
        from pcdet_trail.models.model_utils.post_processing import post_processing

        return post_processing(self, batch_dict)

    @staticmethod
    def generate_recall_record(box_preds, recall_dict, batch_index, data_dict=None, thresh_list=None):
        from pcdet_trail.models.model_utils.post_processing import generate_recall_record

        return generate_recall_record(box_preds, recall_dict, batch_index, data_dict, thresh_list)

    # ---------------------------------------------------------------------------------------- loading
    def _load_state_dict(self, model_state_disk: Dict[str, torch.Tensor], *, strict: bool = True) -> Tuple[dict, dict]:
        """Load the keys whose shape matches (spconv 1.x/2.1 layouts converted); return (state, kept)."""
        state_dict = self.state_dict()
        spconv_keys = find_sparse_conv_weight_keys(self)
        update_model_state = {}
        for key, val in model_state_disk.items():
            if key in spconv_keys and key in state_dict and state_dict[key].shape != val.shape:
                val = convert_spconv_weight(val, state_dict[key].shape)
            if key in state_dict and state_dict[key].shape == val.shape:
                update_model_state[key] = val
        if strict:
            self.load_state_dict(update_model_state)
        else:
            state_dict.update(update_model_state)
            self.load_state_dict(state_dict)
        return state_dict, update_model_state

    def load_params_from_file(self, filename: Union[str, Path], logger: Optional[logging.Logger] = None,
                              to_cpu: bool = False, pre_trained_path: Optional[Union[str, Path]] = None,
                              allow_numpy_scalars: bool = False) -> None:
        """Non-strict load of `model_state` (or a bare state_dict); logs every model key not updated."""
        logger = logger or logging.getLogger("pcdet_trail")
        device = "cpu" if to_cpu or not torch.cuda.is_available() else None
        logger.info(f"==> Loading parameters from checkpoint {filename} to {'CPU' if device == 'cpu' else 'GPU'}")
        checkpoint = load_checkpoint(filename, map_location=device, allow_numpy_scalars=allow_numpy_scalars)
        model_state_disk = model_state_of(checkpoint, filename)
        if pre_trained_path is not None:
            pretrained = load_checkpoint(pre_trained_path, map_location=device, allow_numpy_scalars=allow_numpy_scalars)
            model_state_disk = {**model_state_disk, **model_state_of(pretrained, pre_trained_path)}
        version = checkpoint.get("version", None) if "model_state" in checkpoint else None
        if version is not None:
            logger.info(f"==> Checkpoint trained from version: {version}")
        state_dict, update_model_state = self._load_state_dict(model_state_disk, strict=False)
        for key in state_dict:
            if key not in update_model_state:
                logger.info(f"Not updated weight {key}: {tuple(state_dict[key].shape)}")
        logger.info(f"==> Done (loaded {len(update_model_state)}/{len(state_dict)})")

    def load_params_with_optimizer(self, filename: Union[str, Path], to_cpu: bool = False, optimizer=None,
                                   logger: Optional[logging.Logger] = None,
                                   allow_numpy_scalars: bool = False) -> Tuple[int, int]:
        """Strict load of model and optimizer (resume); returns `(it, epoch)`."""
        logger = logger or logging.getLogger("pcdet_trail")
        device = "cpu" if to_cpu or not torch.cuda.is_available() else None
        logger.info(f"==> Loading parameters from checkpoint {filename} to {'CPU' if device == 'cpu' else 'GPU'}")
        checkpoint = load_checkpoint(filename, map_location=device, allow_numpy_scalars=allow_numpy_scalars)
        epoch = checkpoint.get("epoch", -1)
        it = checkpoint.get("it", 0.0)
        try:
            self._load_state_dict(model_state_of(checkpoint, filename), strict=True)
        except RuntimeError as err:
            first = str(err).splitlines()[0]
            raise CheckpointError(f"checkpoint {filename} does not match the model built from the cfg: {first}") from None
        if optimizer is not None and checkpoint.get("optimizer_state") is not None:
            logger.info(f"==> Loading optimizer parameters from checkpoint {filename} "
                        f"to {'CPU' if device == 'cpu' else 'GPU'}")
            optimizer.load_state_dict(checkpoint["optimizer_state"])
        if "version" in checkpoint:
            logger.info(f"==> Checkpoint trained from version: {checkpoint['version']}")
        logger.info("==> Done")
        return it, epoch


def model_state_of(checkpoint: dict, filename: Union[str, Path]) -> Dict[str, torch.Tensor]:
    """`checkpoint['model_state']`, or the dict itself when it is a bare state_dict of tensors."""
    if "model_state" in checkpoint:
        return checkpoint["model_state"]
    if checkpoint and all(isinstance(v, torch.Tensor) for v in checkpoint.values()):
        return checkpoint
    raise CheckpointError(
        f"checkpoint {filename} has no 'model_state' and is not a bare state_dict (keys: {', '.join(list(checkpoint)[:8])})"
    )
