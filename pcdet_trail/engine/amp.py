"""Mixed precision for training and evaluation (`--use_amp`, cfg `OPTIMIZATION.USE_AMP`).

* CUDA: float16 autocast with a GradScaler (OpenPCDet's `--use_amp`).
* CPU: bfloat16 autocast where the CPU has native bf16 GEMMs (AMX or AVX512-BF16, `cpu_features.bf16_support`);
  elsewhere float32, with one line naming the missing flags. `PCDET_TRAIL_FORCE_BF16=1` forces bf16 on any CPU
  (oneDNN then emulates it: right numbers, slower than float32) for accuracy checks. No GradScaler: bf16 has
  float32's exponent range.

What runs in low precision: the feature extractors, i.e. the detector's `backbone_3d` and `backbone_2d`
modules (the dense 2D convolutions hold most of the FLOPs). Their floating outputs are cast back to float32 as
they leave, so the heads (their losses, box decoding, NMS and IoU) see float32 and run in float32; BatchNorm
keeps float32 statistics inside the region (torch's mixed bf16 BN). A model without those modules is
autocast as a whole (today's CUDA behaviour).
"""
from __future__ import annotations

import contextlib
import contextvars
import logging
from typing import Any, Iterator, List, NamedTuple, Optional, Sequence

import torch
import torch.nn as nn

from pcdet_trail.utils import cpu_features
from pcdet_trail.utils.errors import ConfigError

LOW_PRECISION_MODULES = ("backbone_3d", "backbone_2d")
_LOGGED: set = set()
# the device type whose autocast regions are open (inside `autocast_regions`, between and inside the regions)
_REGIONS_DEVICE: contextvars.ContextVar = contextvars.ContextVar("pcdet_trail_amp_regions", default=None)


class AmpPolicy(NamedTuple):
    enabled: bool
    dtype: Optional[torch.dtype]  # torch.float16 (CUDA), torch.bfloat16 (CPU) or None
    device_type: str
    emulated: bool  # bf16 forced on a CPU without bf16 instructions
    reason: str  # one line for the log


def resolve_amp(device: torch.device, use_amp: bool, force_bf16: Optional[bool] = None,
                support: Optional[cpu_features.Bf16Support] = None) -> AmpPolicy:
    """Which precision `--use_amp` gives on `device`; `force_bf16` None reads env PCDET_TRAIL_FORCE_BF16,
    `support` None detects the CPU."""
    kind = torch.device(device).type
    if not use_amp:
        return AmpPolicy(False, None, kind, False, "")
    if kind == "cuda":
        return AmpPolicy(True, torch.float16, kind, False, "--use_amp: float16 autocast with GradScaler (CUDA)")
    if kind != "cpu":
        return AmpPolicy(False, None, kind, False, f"--use_amp: no mixed precision on {kind}; running in float32")
    support = cpu_features.bf16_support() if support is None else support
    force = cpu_features.force_bf16_requested() if force_bf16 is None else bool(force_bf16)
    if support.supported:
        return AmpPolicy(True, torch.bfloat16, kind, False,
                         f"--use_amp: bfloat16 autocast on the CPU (has {', '.join(support.flags)})")
    if force:
        return AmpPolicy(True, torch.bfloat16, kind, True,
                         f"--use_amp: bfloat16 autocast forced ({cpu_features.FORCE_BF16_ENV}) on a CPU without "
                         f"{support.missing}: emulated, slower than float32")
    return AmpPolicy(False, None, kind, False,
                     f"--use_amp: this CPU has no {support.missing} (bf16 instructions), so training/evaluation "
                     f"run in float32 ({cpu_features.FORCE_BF16_ENV}=1 forces emulated bf16)")


def log_once(logger: logging.Logger, policy: AmpPolicy) -> None:
    """The policy's line, once per process and line."""
    if policy.reason and policy.reason not in _LOGGED:
        _LOGGED.add(policy.reason)
        (logger.info if policy.enabled else logger.warning)(policy.reason)


def to_float32(obj: Any) -> Any:
    """Low-precision floating tensors in `obj` (tensors, dicts, lists, tuples, sparse tensors' features) as
    float32; dicts and lists are updated in place (a batch_dict stays the same object)."""
    if isinstance(obj, torch.Tensor):
        return obj.float() if obj.dtype in (torch.float16, torch.bfloat16) else obj
    if isinstance(obj, dict):
        for key, val in list(obj.items()):
            new = to_float32(val)
            if new is not val:
                obj[key] = new
        return obj
    if isinstance(obj, list):
        obj[:] = [to_float32(v) for v in obj]
        return obj
    if isinstance(obj, tuple) and not hasattr(obj, "_fields"):
        return tuple(to_float32(v) for v in obj)
    features = getattr(obj, "features", None)
    if isinstance(features, torch.Tensor) and hasattr(obj, "replace_feature") \
            and features.dtype in (torch.float16, torch.bfloat16):
        return obj.replace_feature(features.float())
    return obj


def _unwrap(model: nn.Module) -> nn.Module:
    return model.module if hasattr(model, "module") and isinstance(model.module, nn.Module) else model


def region_modules(model: nn.Module, names: Sequence[str] = LOW_PRECISION_MODULES) -> List[nn.Module]:
    """The detector's submodules that run in low precision (those of `names` it has)."""
    inner = _unwrap(model)
    return [m for m in (getattr(inner, n, None) for n in names) if isinstance(m, nn.Module)]


@contextlib.contextmanager
def autocast_regions(model: Optional[nn.Module], device_type: str, dtype: torch.dtype,
                     names: Sequence[str] = LOW_PRECISION_MODULES) -> Iterator[None]:
    """Autocast only the `names` submodules of `model` (outputs back to float32); the whole forward when it has
    none (or `model` is None). Hooks live for the `with` block only, so the model itself is unchanged."""
    modules = region_modules(model, names) if model is not None else []
    if not modules:
        with torch.autocast(device_type=device_type, dtype=dtype):
            yield
        return
    open_contexts: List[Any] = []

    def enter(module: nn.Module, args: Any) -> None:
        ctx = torch.autocast(device_type=device_type, dtype=dtype)
        ctx.__enter__()
        open_contexts.append(ctx)

    def leave(module: nn.Module, args: Any, output: Any) -> Any:
        open_contexts.pop().__exit__(None, None, None)
        return to_float32(output)

    handles = [h for m in modules for h in (m.register_forward_pre_hook(enter), m.register_forward_hook(leave))]
    token = _REGIONS_DEVICE.set(device_type)
    try:
        yield
    finally:
        for handle in handles:
            handle.remove()
        while open_contexts:  # a forward that raised inside a region
            open_contexts.pop().__exit__(None, None, None)
        _REGIONS_DEVICE.reset(token)


def low_precision_active(device_type: str) -> bool:
    """True inside a forward of `device_type` that runs in low precision: torch's autocast is on, or
    `autocast_regions` is open (also between its regions, e.g. in map_to_bev, which runs in float32 but can lay
    out its output for the low-precision module that follows)."""
    return torch.is_autocast_enabled(device_type) or _REGIONS_DEVICE.get() == device_type


class AmpContext:
    """The precision policy of one run: `autocast(model)` for the forward, `scaler` (a GradScaler, enabled for
    float16 only) for the backward; plain float32 when disabled."""

    def __init__(self, device: torch.device, use_amp: bool, init_scale: float = 2.0 ** 16,
                 force_bf16: Optional[bool] = None, policy: Optional[AmpPolicy] = None,
                 modules: Optional[Sequence[str]] = None):
        self.policy = policy if policy is not None else resolve_amp(device, use_amp, force_bf16)
        # cfg OPTIMIZATION.AMP_MODULES: the detector's child modules autocast (empty / None: LOW_PRECISION_MODULES)
        self.modules = tuple(modules) if modules else LOW_PRECISION_MODULES
        self._checked = self.modules == LOW_PRECISION_MODULES  # the default names whatever a detector has
        self.enabled = self.policy.enabled
        self.dtype = self.policy.dtype
        self.device_type = torch.device(device).type
        fp16 = self.enabled and self.dtype == torch.float16
        self.scaler = torch.amp.GradScaler("cuda" if self.device_type == "cuda" else "cpu", enabled=fp16,
                                           init_scale=init_scale)

    def autocast(self, model: Optional[nn.Module] = None):
        """A context for the forward: low-precision regions of `model` (whole forward without a model)."""
        if not self.enabled:
            return contextlib.nullcontext()
        if not self._checked and model is not None:
            check_modules(model, self.modules)
            self._checked = True
        return autocast_regions(model, self.device_type, self.dtype, self.modules)


def check_modules(model: nn.Module, names: Sequence[str]) -> None:
    """Every name of cfg OPTIMIZATION.AMP_MODULES is a child module of the detector (else a ConfigError)."""
    inner = _unwrap(model)
    children = [n for n, _ in inner.named_children()]
    missing = [n for n in names if not isinstance(getattr(inner, n, None), nn.Module)]
    if missing:
        raise ConfigError(f"OPTIMIZATION.AMP_MODULES: {', '.join(map(repr, missing))} is not a module of "
                          f"{type(inner).__name__}; expected some of {', '.join(children)}")
