"""Pre-trained backbone -> fine-tuning detector: which checkpoint tensors are taken, adapted or skipped.

Registered with `pcdet_trail.utils.checkpoint.register_transfer_rule` on import (the detector registry imports
it with `TrailPretrain`), so it runs on every checkpoint state before its keys are matched against a model,
e.g. `--pretrained_model` (non-strict: OpenPCDet's `pcdet/models/detectors/detector3d_template.py` keeps the
keys whose shape matches). Rules, per checkpoint key:

* **taken**: the model has the key with the same shape (or a spconv 1.x / 2.1 layout the loader converts);
* **adapted (input channels)**: the model's tensor differs only in its *input-channel* axis and has fewer
  input channels than the checkpoint's (Waymo -> KITTI: 5 point features x, y, z, intensity, elongation vs
  4; PointNet++'s first SA layer 3 + 2 vs 3 + 1). The first C_in input channels are taken (the rule picked
  over skipping the layer: the x, y, z, intensity filters of the first layer are kept). Both datasets
  order the features x, y, z, intensity first, so the kept channels mean the same inputs and the dropped
  ones (elongation) have no counterpart. The input axis is the last one of a 5-D (sparse-conv, spconv >= 2.2
  `[out, kD, kH, kW, in]`) weight and axis 1 of a dense conv / linear weight;
* **skipped, not in the model**: e.g. the TraIL MAE, D&S head and prototypes (`trail_*`);
* **skipped, shape mismatch**: anything else whose shape differs (the model keeps its initialisation).

Every decision is logged (counts, and each adapted / mismatched key with both shapes); the returned report
lists the keys per category.
"""
from __future__ import annotations

import logging
from typing import Dict, List, Optional, Tuple

import torch

from pcdet_trail.utils.checkpoint import register_transfer_rule

Report = Dict[str, List[str]]


def _input_axis(key: str, value: torch.Tensor) -> Optional[int]:
    if not key.endswith("weight") or value.dim() < 2:
        return None
    return 4 if value.dim() == 5 else 1  # sparse conv [out, kD, kH, kW, in]; conv / linear [out, in, ...]


def adapt_input_channels(key: str, disk: torch.Tensor, target: torch.Tensor) -> Optional[torch.Tensor]:
    """The checkpoint tensor cut to the model's input channels, or None when the rule does not apply."""
    axis = _input_axis(key, target)
    if axis is None or disk.dim() != target.dim():
        return None
    other_same = all(disk.shape[d] == target.shape[d] for d in range(disk.dim()) if d != axis)
    if not other_same or disk.shape[axis] <= target.shape[axis]:
        return None
    return disk.narrow(axis, 0, target.shape[axis]).contiguous()


def _layout_convertible(disk: torch.Tensor, target: torch.Tensor) -> bool:
    """A 5-D sparse-conv weight with the same element count (another spconv layout the loader converts)."""
    return disk.dim() == 5 and disk.numel() == target.numel()


def adapt_pretrained_state(model_state_disk: Dict[str, torch.Tensor], model_state: Dict[str, torch.Tensor],
                           logger: Optional[logging.Logger] = None) -> Tuple[Dict[str, torch.Tensor], Report]:
    """(checkpoint state with input-channel adaptations applied, report {'taken', 'adapted', 'not_in_model',
    'shape_mismatch'}); logs the report. Keys are never renamed."""
    logger = logger or logging.getLogger("pcdet_trail")
    report: Report = {"taken": [], "adapted": [], "not_in_model": [], "shape_mismatch": []}
    out = dict(model_state_disk)
    for key, value in model_state_disk.items():
        if key not in model_state:
            report["not_in_model"].append(key)
            continue
        target = model_state[key]
        if value.shape == target.shape or _layout_convertible(value, target):
            report["taken"].append(key)
            continue
        adapted = adapt_input_channels(key, value, target)
        if adapted is not None:
            out[key] = adapted
            report["adapted"].append(key)
            logger.info(f"Pre-trained {key}: first {tuple(target.shape)} input channels of checkpoint "
                        f"{tuple(value.shape)} taken (input features are a prefix: x, y, z, intensity, ...)")
            continue
        report["shape_mismatch"].append(key)
        logger.info(f"Pre-trained {key} skipped: shape mismatch, checkpoint {tuple(value.shape)} vs model "
                    f"{tuple(target.shape)}")
    not_in_model = sorted({key.split(".")[0] for key in report["not_in_model"]})
    logger.info(f"==> Pre-trained weights: {len(report['taken'])} taken, {len(report['adapted'])} adapted "
                f"(input channels), {len(report['shape_mismatch'])} skipped (shape mismatch), "
                f"{len(report['not_in_model'])} skipped (not in the model: {', '.join(not_in_model) or '-'})")
    return out, report


def input_channel_rule(disk_state: Dict[str, torch.Tensor], model_state: Dict[str, torch.Tensor]
                       ) -> Dict[str, torch.Tensor]:
    """The transfer rule registered with `register_transfer_rule`: `adapt_pretrained_state` without the report.
    Logs only when the checkpoint does not fit the model exactly (pre-training -> fine-tuning)."""
    fits = all(key in model_state and model_state[key].shape == value.shape for key, value in disk_state.items())
    if fits:
        return disk_state
    return adapt_pretrained_state(disk_state, model_state)[0]


register_transfer_rule(input_channel_rule)
