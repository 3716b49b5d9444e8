"""Model entry points (OpenPCDet's `pcdet.models`): `build_network`, `load_data_to_gpu`, `model_fn_decorator`."""
from __future__ import annotations

from collections import namedtuple
from typing import Any, Callable, Dict, Optional, Union

import numpy as np
import torch

from pcdet_trail.models.detectors import build_detector

# keys that stay as they are (strings, calibration objects, metadata)
_KEEP_AS_IS = {"frame_id", "metadata", "calib", "image_paths", "ori_shape", "img_process_infos"}
_INT_KEYS = {"image_shape"}


def build_network(model_cfg, num_class: int, dataset) -> torch.nn.Module:
    """Build `model_cfg.NAME` from the detector registry (OpenPCDet's signature)."""
    return build_detector(model_cfg=model_cfg, num_class=num_class, dataset=dataset)


def load_data_to_device(batch_dict: Dict[str, Any], device: Union[str, torch.device]) -> Dict[str, Any]:
    """Numpy arrays -> float tensors on `device` in place (int for `image_shape`), other values untouched."""
    for key, val in batch_dict.items():
        if key in _KEEP_AS_IS or not isinstance(val, np.ndarray):
            continue
        if key in _INT_KEYS:
            batch_dict[key] = torch.from_numpy(val).int().to(device)
        elif val.dtype.kind in "US" or val.dtype == object:
            continue
        else:
            batch_dict[key] = torch.from_numpy(val).float().to(device)
    return batch_dict


def load_data_to_gpu(batch_dict: Dict[str, Any], device: Optional[Union[str, torch.device]] = None) -> Dict[str, Any]:
    """OpenPCDet's name; moves to CUDA when available, otherwise to the CPU (as tensors)."""
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    return load_data_to_device(batch_dict, device)


ModelReturn = namedtuple("ModelReturn", ["loss", "tb_dict", "disp_dict"])


def model_fn_decorator() -> Callable:
    """`model_func(model, batch_dict) -> ModelReturn(loss, tb_dict, disp_dict)`; moves data and steps global_step."""

    def model_func(model: torch.nn.Module, batch_dict: Dict[str, Any]) -> ModelReturn:
        device = next(model.parameters()).device
        load_data_to_device(batch_dict, device)
        ret_dict, tb_dict, disp_dict = model(batch_dict)
        loss = ret_dict["loss"].mean()
        target = model.module if hasattr(model, "module") else model
        target.update_global_step()
        return ModelReturn(loss, tb_dict, disp_dict)

    return model_func


__all__ = ["build_network", "load_data_to_gpu", "load_data_to_device", "model_fn_decorator", "ModelReturn"]
