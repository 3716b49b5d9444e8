"""Which arithmetic a fine-tuning takes when the user does not say (issue 36 item 4), and one line saying why.

`--use_amp` (OpenPCDet's flag) stays opt-in for `scripts/train.py`, as in OpenPCDet. The quickstart and the
label-efficiency campaign choose for the user: bf16 autocast of the feature extractors (`engine/amp.py`) on a CPU
with native bf16 instructions, because it was measured there (`BF16_EVIDENCE`) to sit inside the protocol's
own noise at about half the wall time; float32 everywhere else:
* a CPU without AMX / AVX512-BF16: oneDNN would emulate bf16, slower than float32;
* CUDA: OpenPCDet's float16 autocast has not been measured on the protocol (it stays `--use_amp`).
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import torch

from pcdet_trail.utils import cpu_features

CHOICES = ("auto", "fp32", "bf16")
# what makes bf16 the default (BENCHMARKS.md, "bf16 against float32"; `python -m benchmarks.campaign report
# --protocol v2_s800`): the paired differences of the same runs in bf16 and in float32, against the spread that
# a 1e-6 nudge of the init alone gives (the chaos control)
BF16_EVIDENCE = "bf16 − float32 measured inside protocol v2_s800's noise, BENCHMARKS.md"


class Precision(NamedTuple):
    use_amp: bool  # pass `--use_amp` (bf16 autocast on the CPU, `engine.amp.resolve_amp`)
    name: str  # 'bf16' / 'float32'
    reason: str  # one line for the console


def choose(requested: str = "auto", device: Optional[str] = None,
           support: Optional[cpu_features.Bf16Support] = None) -> Precision:
    """The precision of a run: `requested` 'fp32' / 'bf16' as given, 'auto' by the device (None: where
    `scripts/train.py` runs, CUDA when there is one) and the CPU (`support` None detects it)."""
    if requested not in CHOICES:
        raise ValueError(f"precision: '{requested}' is not one of {', '.join(CHOICES)}")
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    if requested == "fp32":
        return Precision(False, "float32", "float32 (asked for)")
    if device != "cpu":
        if requested == "bf16":
            return Precision(True, "float16", f"float16 autocast with GradScaler (--use_amp on {device}; bf16 is "
                                              f"the CPU's low precision)")
        return Precision(False, "float32", f"float32 (auto: float16 autocast on {device} is not measured on the "
                                           f"protocol; --precision bf16 / --use_amp opts in)")
    support = cpu_features.bf16_support() if support is None else support
    if support.supported:
        why = "asked for" if requested == "bf16" else (f"auto: this CPU has {', '.join(support.flags)}; "
                                                      f"{BF16_EVIDENCE}; --precision fp32 opts out")
        return Precision(True, "bf16", f"bf16 autocast of backbone_3d / backbone_2d ({why})")
    if requested == "bf16" and cpu_features.force_bf16_requested():
        return Precision(True, "bf16", f"bf16 autocast, emulated ({cpu_features.FORCE_BF16_ENV}=1 on a CPU without "
                                       f"{support.missing}: slower than float32)")
    if requested == "bf16":
        return Precision(False, "float32", f"float32: bf16 asked for, but this CPU has no {support.missing} (set "
                                           f"{cpu_features.FORCE_BF16_ENV}=1 for emulated bf16)")
    return Precision(False, "float32", f"float32 (auto: this CPU has no {support.missing}, where bf16 would be "
                                       f"emulated and slower)")
