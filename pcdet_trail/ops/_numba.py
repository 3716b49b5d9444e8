"""numba as an optional accelerator of the CPU ops.

Every op that has a numba kernel also has a torch path (the one CUDA tensors run). numba is used for CPU
tensors when it imports and `PCDET_TRAIL_NO_NUMBA` is unset (or "0"); otherwise the CPU runs the torch
paths, with the same results, and the first such call logs one line saying so.

`njit` is numba's decorator when numba is usable and the identity otherwise, so modules that define
kernels import without numba (their plain-Python bodies are then only run by code that has no torch
path, such as the KITTI evaluator's matching loops).
"""
from __future__ import annotations

import logging
import os
from typing import Callable, Optional, Tuple

import torch

ENV_DISABLE = "PCDET_TRAIL_NO_NUMBA"

# Slowdown of the torch paths (and of the KITTI evaluator's plain-Python matching) on the CPU against the
# numba kernels, process CPU time at 1 thread, measured by `python benchmarks/bench_point_ops.py --numba-factor`
# (FPS 16384 -> 4096, ball query 2048 x 20000, voxelization and rule books of a 20 000-point KITTI frame,
# SubM conv 16 -> 16, rotated IoU 500 x 500, rotated NMS of 4096 boxes) and on 120 evaluator frames.
MEASURED_SLOWDOWN = ("2-75x (KITTI evaluator ~75x, ball query ~70x, rotated NMS ~25x, FPS ~10x, rotated IoU ~7x, "
                     "voxelization ~6x, rule books ~5x, sparse conv ~2x)")

_LOG = logging.getLogger(__name__)


def _load() -> Tuple[Optional[object], str]:
    """(numba module or None, why it is not used)."""
    flag = os.environ.get(ENV_DISABLE, "")
    if flag not in ("", "0"):
        return None, f"{ENV_DISABLE}={flag}"
    try:
        import numba
    except Exception as err:  # ImportError, or a numba that does not support this Python / numpy
        return None, f"numba is not importable ({type(err).__name__}: {err})"
    return numba, ""


numba, UNAVAILABLE_REASON = _load()
AVAILABLE: bool = numba is not None
_noted = False


def njit(*args, **kwargs) -> Callable:
    """`numba.njit` when numba is usable, else a decorator that returns the plain Python function."""
    if AVAILABLE:
        return numba.njit(*args, **kwargs)
    if len(args) == 1 and callable(args[0]) and not kwargs:
        return args[0]
    return lambda fn: fn


def note_fallback() -> None:
    """Log, once per process, that CPU ops run their torch paths and how much slower that was measured."""
    global _noted
    if not _noted:
        _noted = True
        remedy = f"unset {ENV_DISABLE}" if UNAVAILABLE_REASON.startswith(ENV_DISABLE) else "`pip install numba`"
        _LOG.warning("pcdet_trail: %s, so CPU ops run their torch paths (same results, measured %s slower; "
                     "%s to speed them up)", UNAVAILABLE_REASON, MEASURED_SLOWDOWN, remedy)


def use_kernels(device: torch.device) -> bool:
    """True when a CPU op on `device` should run its numba kernel (logs the fallback once otherwise)."""
    if device.type != "cpu":
        return False
    if not AVAILABLE:
        note_fallback()
    return AVAILABLE


def require(what: str) -> None:
    """One-line error for an explicit numba backend request when numba is not usable."""
    if not AVAILABLE:
        raise ValueError(f"{what}: backend 'numba' requested but {UNAVAILABLE_REASON}; use backend=None or 'torch'")
