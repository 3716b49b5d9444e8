"""Checkpoint I/O in OpenPCDet's format: `{epoch, it, model_state, optimizer_state, version}`.

Writing: always atomic (temporary file, fsync, rename), legacy (non-zip) torch pickle like OpenPCDet, and only
plain python/tensor values inside so that `torch.load(weights_only=True)` reads it.

Reading: `weights_only=True` always. OpenPCDet's own training checkpoints hold numpy scalars in the optimizer
state (its OneCycle scheduler writes `np.float64` learning rates), which the safe loader refuses. Pass
`allow_numpy_scalars=True` (CLI: `--allow_numpy_scalars`) to allow exactly the numpy scalar and dtype types —
still a `weights_only` load, never an arbitrary unpickle.
"""
from __future__ import annotations

import io
import numbers
import os
import pickle
import re
from collections import OrderedDict
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np
import torch

from pcdet_trail.utils.common_utils import atomic_write_bytes


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, corrupt, or does not fit the model; the message names the file."""


def _plain(value: Any) -> Any:
    """Numpy scalars/arrays -> python numbers/tensors, recursively (so weights_only loading works)."""
    if isinstance(value, torch.Tensor):
        return value
    if isinstance(value, np.ndarray):
        return torch.from_numpy(value.copy())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        items = [(key, _plain(val)) for key, val in value.items()]
        return OrderedDict(items) if isinstance(value, OrderedDict) else dict(items)
    if isinstance(value, (list, tuple)):
        return type(value)(_plain(v) for v in value)
    if isinstance(value, numbers.Number) or value is None or isinstance(value, (str, bytes)):
        return value
    raise CheckpointError(f"cannot store a {type(value).__name__} in a checkpoint (only tensors and plain values)")


def model_state_to_cpu(model_state: "OrderedDict[str, torch.Tensor]") -> "OrderedDict[str, torch.Tensor]":
    return OrderedDict((key, val.cpu()) for key, val in model_state.items())


def checkpoint_state(model: Optional[torch.nn.Module] = None, optimizer: Optional[torch.optim.Optimizer] = None,
                     epoch: Optional[int] = None, it: Optional[int] = None) -> dict:
    """OpenPCDet's checkpoint dict; a DDP wrapper is unwrapped (no `module.` prefix ever)."""
    from pcdet_trail.version import VERSION_TAG

    optim_state = _plain(optimizer.state_dict()) if optimizer is not None else None
    if model is not None:
        if isinstance(model, torch.nn.parallel.DistributedDataParallel):
            model = model.module
        model_state = model_state_to_cpu(model.state_dict())
    else:
        model_state = None
    return {"epoch": epoch, "it": it, "model_state": model_state, "optimizer_state": optim_state,
            "version": VERSION_TAG}


def save_checkpoint(state: dict, filename: Union[str, Path] = "checkpoint") -> Path:
    """Write `<filename>.pth` atomically; returns the path written."""
    path = Path(f"{filename}.pth")
    buffer = io.BytesIO()
    torch.save(_plain(state), buffer, _use_new_zipfile_serialization=False)
    atomic_write_bytes(path, buffer.getvalue())
    return path


def _numpy_safe_globals() -> list:
    """The numpy types an OpenPCDet optimizer state may pickle (scalars and their dtypes)."""
    scalar_reconstruct = getattr(np, "_core", np.core).multiarray.scalar
    dtypes = [type(np.dtype(t)) for t in (np.float64, np.float32, np.int64, np.int32, np.bool_)]
    return [scalar_reconstruct, np.dtype, *dtypes]


def load_checkpoint(filename: Union[str, Path], map_location: Any = "cpu", allow_numpy_scalars: bool = False) -> dict:
    """`torch.load(weights_only=True)` with one-line errors for a missing, truncated or unsafe file."""
    path = Path(filename)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    if path.stat().st_size == 0:
        raise CheckpointError(f"checkpoint {path} is empty (0 bytes)")
    try:
        if allow_numpy_scalars:
            with torch.serialization.safe_globals(_numpy_safe_globals()):
                checkpoint = torch.load(path, map_location=map_location, weights_only=True)
        else:
            checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        message = str(err)
        unsupported = re.search(r"Unsupported global: GLOBAL (\S+)", message)
        if unsupported and "numpy" in unsupported.group(1) and not allow_numpy_scalars:
            raise CheckpointError(
                f"checkpoint {path} holds numpy scalars (an OpenPCDet training checkpoint); if you trust it, load "
                f"it with allow_numpy_scalars=True (CLI: --allow_numpy_scalars)"
            ) from None
        if unsupported:
            raise CheckpointError(f"checkpoint {path} cannot be loaded safely: it pickles {unsupported.group(1)}, "
                                  f"which is not a tensor or plain value") from None
        raise CheckpointError(f"{path} is not a torch checkpoint (or is corrupt)") from None
    except Exception as err:  # the unpickler raises many types on junk bytes; one line for all of them
        detail = str(err).splitlines()[0][:160] if str(err) else "no detail"
        raise CheckpointError(f"{path} is not a torch checkpoint, or is corrupt or truncated "
                              f"({type(err).__name__}: {detail})") from None
    if not isinstance(checkpoint, dict):
        raise CheckpointError(f"checkpoint {path} holds a {type(checkpoint).__name__}, expected a dict")
    return checkpoint


def remove_file_quietly(path: Union[str, Path]) -> None:
    try:
        os.remove(path)
    except FileNotFoundError:
        pass
