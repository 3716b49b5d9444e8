"""The fine-tuning protocols of the label-efficiency campaign, by name.

A protocol fixes everything a run's number depends on except its init, label ratio and two seeds: the simulated
sets, the schedule and how the result is read off. Runs of different protocols are never pooled.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Dict, Optional, Tuple


@dataclass(frozen=True)
class Protocol:
    name: str
    summary: str
    kitti_frames: int  # simulated KITTI-format frames of simulator seed `sim_seed`: half train, half val
    finetune_iters: int  # optimiser steps at every label ratio (epochs follow from the labelled frames)
    sim_seed: int = 0
    batch: int = 2
    ema_decay: float = 0.99  # OPTIMIZATION.EMA_DECAY of every fine-tuning (evaluated beside the final weights)
    precise_bn_passes: int = 2  # BatchNorm statistics recomputed for the final and EMA weights (tools/precise_bn.py)
    readout: str = "final_pbn"  # the evaluation the tables lead with: final / ema / final_pbn / ema_pbn / last<K>
    kept_checkpoints: int = 5  # the last epoch checkpoints kept (the mean-of-last-K evaluation reads them)
    pretrain_frames: int = 200  # simulated frames of `pretrain_seed` behind every pre-trained init (train half used)
    pretrain_seed: int = 7
    pretrain_iters: int = 400  # steps of the supervised positive control's training
    detector_cfg: str = "cfgs/kitti_models/second_tiny.yaml"
    finetune_sets: Tuple[str, ...] = ()  # extra --set pairs of every fine-tuning (e.g. a backbone LR scale)

    @property
    def train_frames(self) -> int:
        return self.kitti_frames // 2

    @property
    def val_frames(self) -> int:
        return self.kitti_frames - self.kitti_frames // 2

    def labelled_frames(self, ratio: float) -> int:
        return min(self.train_frames, max(1, round(ratio * self.train_frames)))

    def epochs(self, ratio: float) -> int:
        """Epochs that give `finetune_iters` steps at `ratio` (the last one may be longer)."""
        steps_per_epoch = math.ceil(self.labelled_frames(ratio) / self.batch)
        return max(1, math.ceil(self.finetune_iters / steps_per_epoch))

    def checkpoint_interval(self, ratio: float) -> int:
        """Epochs between saved checkpoints: the kept ones span about the last 40 % of the schedule, and the
        last epoch is always one of them (the interval divides the epochs)."""
        epochs = self.epochs(ratio)
        target = max(1, round(0.4 * epochs / self.kept_checkpoints))
        return max(d for d in range(1, target + 1) if epochs % d == 0)

    @property
    def precision(self) -> str:
        """'bf16' when the fine-tunings run under `OPTIMIZATION.USE_AMP` (bf16 autocast on the CPU), else 'float32'."""
        pairs = dict(zip(self.finetune_sets[0::2], self.finetune_sets[1::2]))
        return "bf16" if str(pairs.get("OPTIMIZATION.USE_AMP", "")).lower() == "true" else "float32"

    def as_dict(self) -> Dict:
        return asdict(self)


PROTOCOLS: Dict[str, Protocol] = {
    # the benchmark of 2026-12-18..22 (BENCHMARKS.md): 40 train / 40 val frames, 20 % = 8 labelled, 400 steps
    "v1": Protocol("v1", "80 simulated frames (40 train / 40 val), 400 steps", kitti_frames=80, finetune_iters=400),
    # protocol v2: 200 train / 200 val frames (20 % = 40 labelled), 400 steps, read off the weight average
    "v2": Protocol("v2", "400 simulated frames (200 train / 200 val), 400 steps", kitti_frames=400,
                   finetune_iters=400),
    # protocol v2's schedule probe: the same runs with half and twice the steps (has scratch stopped rising?)
    "v2_s200": Protocol("v2_s200", "protocol v2 with 200 steps", kitti_frames=400, finetune_iters=200),
    "v2_s800": Protocol("v2_s800", "protocol v2 with 800 steps", kitti_frames=400, finetune_iters=800),
    # scratch rose 53 -> 80 mAP from 400 to 800 steps (BENCHMARKS.md): where does it stop?
    "v2_s1600": Protocol("v2_s1600", "protocol v2 with 1600 steps", kitti_frames=400, finetune_iters=1600),
    # fine-tuning moves every backbone by about its own norm in 400 steps, the pre-trained ones most
    # (benchmarks/finetune_drift.py): the same runs with both backbones at 0.3x the LR, scratch's included
    "v2_lrs03": Protocol("v2_lrs03", "protocol v2 with the backbones at 0.3x the LR", kitti_frames=400,
                         finetune_iters=400,
                         finetune_sets=("OPTIMIZATION.LR_SCALE", "backbone_3d:0.3,backbone_2d:0.3")),
    # issue 36 item 3: the v3 runs fine-tuned (and evaluated) under the engine's bf16 autocast, where the CPU has
    # AVX512-BF16 or AMX; paired with v2_s800 by seed on one machine, bf16 may become the default once it sits
    # within the protocol's noise
    "v2_s800_bf16": Protocol("v2_s800_bf16", "protocol v2 with 800 steps, in bf16 (OPTIMIZATION.USE_AMP)",
                             kitti_frames=400, finetune_iters=800, finetune_sets=("OPTIMIZATION.USE_AMP", "True")),
    # tiny sizes for the tests and `--smoke`: checks the pipeline in minutes
    "smoke": Protocol("smoke", "8 simulated frames, 4 steps", kitti_frames=8, finetune_iters=4, pretrain_frames=8,
                      pretrain_iters=4, kept_checkpoints=2, precise_bn_passes=1),
}
DEFAULT_PROTOCOL = "v2_s800"  # protocol v2 at the steps where scratch has stopped rising (BENCHMARKS.md)
PRECISION_SIBLING = {"v2_s800": "v2_s800_bf16"}  # a protocol -> the same runs in bf16
SCHEDULE_FAMILY = {"v2": ("v2_s200", "v2", "v2_s800", "v2_s1600")}  # protocols that differ from the key's in steps only


def default_protocol(support=None) -> str:
    """The campaign's protocol when none is named: DEFAULT_PROTOCOL, in bf16 (its PRECISION_SIBLING) on a CPU
    with native bf16 instructions (`pcdet_trail.engine.precision`: measured inside the protocol's noise at about
    half the wall time); `support` None detects the CPU."""
    from pcdet_trail.engine.precision import choose

    return PRECISION_SIBLING[DEFAULT_PROTOCOL] if choose("auto", "cpu", support).use_amp else DEFAULT_PROTOCOL


def precision_line(protocol: Protocol, support=None) -> str:
    """Which arithmetic `protocol`'s fine-tunings run in, and why (printed when a campaign starts)."""
    from pcdet_trail.utils.cpu_features import bf16_support

    support = bf16_support() if support is None else support
    cpu = f"this CPU has {', '.join(support.flags)}" if support.supported else f"this CPU has no {support.missing}"
    if protocol.precision == "bf16":
        return f"bf16 autocast of backbone_3d / backbone_2d (protocol {protocol.name} sets OPTIMIZATION.USE_AMP; {cpu})"
    sibling = PRECISION_SIBLING.get(protocol.name)
    return f"float32 (protocol {protocol.name}" + (f"; its bf16 runs are {sibling}" if sibling else "") + f"; {cpu})"


def check_precision(protocol: Protocol, support=None, force: Optional[bool] = None) -> None:
    """A bf16 protocol on a CPU without bf16 instructions would run in float32 under the bf16 name: refuse."""
    from pcdet_trail.utils.cpu_features import bf16_support, force_bf16_requested, FORCE_BF16_ENV

    if protocol.precision != "bf16":
        return
    support = bf16_support() if support is None else support
    force = force_bf16_requested() if force is None else force
    if not support.supported and not force:
        base = next((k for k, v in PRECISION_SIBLING.items() if v == protocol.name), None)
        raise SystemExit(f"campaign: error: protocol '{protocol.name}' fine-tunes in bf16, and this CPU has no "
                         f"{support.missing}: its runs would be float32 under a bf16 name. Run "
                         + (f"'{base}' " if base else "a float32 protocol ") + f"instead (or set {FORCE_BF16_ENV}=1 "
                         f"for emulated bf16, slower than float32)")


def get_protocol(name: str) -> Protocol:
    if name not in PROTOCOLS:
        raise SystemExit(f"campaign: error: unknown protocol '{name}'; expected one of {', '.join(PROTOCOLS)}")
    return PROTOCOLS[name]
