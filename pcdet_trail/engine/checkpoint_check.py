"""One-line errors when a checkpoint does not fit the model built from the cfg (before any weight is loaded).

`Detector3DTemplate.load_params_from_file` is non-strict by design (fine-tuning drops mismatched heads), so
evaluating a checkpoint of another cfg would silently run a half-initialised model. These checks compare
key names and element counts (a spconv-1.x/2.1 weight has the same count in another layout, which the loader
converts).
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Sequence, Tuple, Union

import torch

from pcdet_trail.models.detectors.detector3d_template import model_state_of
from pcdet_trail.utils.checkpoint import CheckpointError, load_checkpoint

PathLike = Union[str, Path]


def _disk_state(paths: Sequence[PathLike], allow_numpy_scalars: bool = False) -> Dict[str, torch.Tensor]:
    state: Dict[str, torch.Tensor] = {}
    for path in paths:
        checkpoint = load_checkpoint(path, map_location="cpu", allow_numpy_scalars=allow_numpy_scalars)
        state.update(model_state_of(checkpoint, path))
    return state


def compare_state(model: torch.nn.Module, disk: Dict[str, torch.Tensor]) -> Tuple[List[str], List[str], int]:
    """(model keys missing on disk, keys whose element count differs, number of keys that fit)."""
    missing, wrong = [], []
    for key, val in model.state_dict().items():
        if key not in disk:
            missing.append(key)
        elif disk[key].numel() != val.numel():
            wrong.append(f"{key}: checkpoint {tuple(disk[key].shape)} vs model {tuple(val.shape)}")
    fitting = len(model.state_dict()) - len(missing) - len(wrong)
    return missing, wrong, fitting


def _examples(items: List[str], limit: int = 3) -> str:
    return ", ".join(items[:limit]) + (", ..." if len(items) > limit else "")


def check_checkpoint_matches(model: torch.nn.Module, path: PathLike, what: str = "checkpoint",
                             extra_paths: Sequence[PathLike] = (), allow_numpy_scalars: bool = False) -> None:
    """Raise CheckpointError unless every model tensor is in the file(s) with the right size."""
    if path is None:
        raise CheckpointError(f"{what}: no checkpoint given (pass --ckpt FILE)")
    disk = _disk_state([path, *[p for p in extra_paths if p is not None]], allow_numpy_scalars)
    missing, wrong, _ = compare_state(model, disk)
    if not missing and not wrong:
        return
    total = len(model.state_dict())
    parts = []
    if missing:
        parts.append(f"{len(missing)}/{total} model tensors missing (e.g. {_examples(missing)})")
    if wrong:
        parts.append(f"{len(wrong)} of a different size (e.g. {_examples(wrong, 2)})")
    raise CheckpointError(f"{what} {path} does not match the model of the cfg: {'; '.join(parts)}; "
                          f"was it trained with another cfg (CLASS_NAMES, MODEL)?")


def check_pretrained_overlap(model: torch.nn.Module, path: PathLike, allow_numpy_scalars: bool = False) -> None:
    """Raise CheckpointError when a --pretrained_model file shares no tensor with the model."""
    disk = _disk_state([path], allow_numpy_scalars)
    _, _, fitting = compare_state(model, disk)
    if fitting == 0:
        raise CheckpointError(f"--pretrained_model {path} shares no tensor with the model of the cfg "
                              f"(0/{len(model.state_dict())} keys fit); wrong file or wrong --cfg_file?")
