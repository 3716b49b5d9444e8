"""An exponential moving average of the weights (`OPTIMIZATION.EMA_DECAY`), saved as ordinary checkpoints.

Why: the label-efficiency benchmark's runs end in different places for the same data (training on few labels is
sensitive to floating-point rounding); the average of the last few hundred steps' weights moves less between runs
than the last step's. OpenPCDet has no such key: with `EMA_DECAY` absent or 0 nothing changes.

`WeightEMA.update` after every optimiser step: ema = d * ema + (1 - d) * weights, with the usual warm-up
d_t = min(decay, (1 + t) / (10 + t)), so the first steps do not drag the random init along. Floating-point
buffers (BatchNorm's running mean / var) are averaged the same way; integer ones (`num_batches_tracked`) copied.
Every epoch checkpoint `ckpt/checkpoint_epoch_<E>.pth` gets a twin `ema/checkpoint_epoch_<E>.pth`: OpenPCDet's
checkpoint dict with the averaged weights as `model_state` (no optimizer state), so `scripts/test.py --ckpt`,
`--pretrained_model` and OpenPCDet itself read it as any checkpoint; it also holds `ema_updates` for resuming.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Dict, Optional, Union

import torch

from pcdet_trail.engine import dist as dist_utils
from pcdet_trail.utils.checkpoint import load_checkpoint, model_state_to_cpu, rotate_checkpoints, save_checkpoint
from pcdet_trail.version import VERSION_TAG

PathLike = Union[str, Path]
EMA_DIR_NAME = "ema"  # beside ckpt/ in the run's output folder


def ema_decay(optim_cfg) -> float:
    """OPTIMIZATION.EMA_DECAY as a float in [0, 1) (0 or absent: off); a clear error otherwise."""
    value = (optim_cfg or {}).get("EMA_DECAY", 0.0) or 0.0
    try:
        decay = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"OPTIMIZATION.EMA_DECAY: expected a number in [0, 1), got {value!r}") from None
    if not 0.0 <= decay < 1.0:
        raise ValueError(f"OPTIMIZATION.EMA_DECAY: expected a number in [0, 1) (0: off), got {decay}")
    return decay


class WeightEMA:
    """The moving average of a model's state_dict (parameters and buffers)."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = float(decay)
        self.updates = 0
        self.state: Dict[str, torch.Tensor] = {k: v.detach().clone()
                                               for k, v in dist_utils.unwrap_model(model).state_dict().items()}

    def current_decay(self) -> float:
        return min(self.decay, (1.0 + self.updates) / (10.0 + self.updates))

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        self.updates += 1
        d = self.current_decay()
        for key, value in dist_utils.unwrap_model(model).state_dict().items():
            avg = self.state[key]
            if avg.dtype.is_floating_point:
                avg.mul_(d).add_(value.detach().to(avg.dtype), alpha=1.0 - d)
            else:
                avg.copy_(value)

    def checkpoint(self, epoch: int, it: int) -> dict:
        """OpenPCDet's checkpoint dict holding the averaged weights."""
        return {"epoch": epoch, "it": it, "model_state": model_state_to_cpu(self.state), "optimizer_state": None,
                "version": VERSION_TAG, "ema_updates": self.updates, "ema_decay": self.decay}

    def load(self, path: PathLike) -> None:
        """Continue from an `ema/checkpoint_epoch_<E>.pth` written by `save`."""
        ckpt = load_checkpoint(str(path), map_location="cpu")
        missing = sorted(set(self.state) - set(ckpt["model_state"]))
        if missing:
            raise ValueError(f"{path}: EMA checkpoint lacks {len(missing)} keys of the model (first: {missing[0]})")
        for key, avg in self.state.items():
            avg.copy_(ckpt["model_state"][key].to(avg.dtype))
        self.updates = int(ckpt.get("ema_updates", 0))

    def save(self, ema_dir: PathLike, epoch: int, it: int, max_ckpt_save_num: int) -> Path:
        ema_dir = Path(ema_dir)
        ema_dir.mkdir(parents=True, exist_ok=True)
        path = save_checkpoint(self.checkpoint(epoch, it), filename=ema_dir / f"checkpoint_epoch_{epoch}")
        rotate_checkpoints(ema_dir, max_ckpt_save_num)
        return path


def ema_dir_of(ckpt_dir: PathLike) -> Path:
    return Path(ckpt_dir).parent / EMA_DIR_NAME


def build_ema(model: torch.nn.Module, optim_cfg, ckpt_dir: PathLike, start_epoch: int,
              logger: Optional[logging.Logger] = None) -> Optional[WeightEMA]:
    """The run's WeightEMA (None when OPTIMIZATION.EMA_DECAY is off), resumed from `ema/checkpoint_epoch_<start>`
    when the run resumes at `start_epoch` > 0 and that file exists."""
    decay = ema_decay(optim_cfg)
    if decay == 0.0:
        return None
    logger = logger or logging.getLogger("pcdet_trail")
    ema = WeightEMA(model, decay)
    resume = ema_dir_of(ckpt_dir) / f"checkpoint_epoch_{start_epoch}.pth"
    if start_epoch > 0 and resume.is_file():
        ema.load(resume)
        logger.info(f"OPTIMIZATION.EMA_DECAY {decay}: weight average resumed from {resume} ({ema.updates} updates)")
    elif start_epoch > 0:
        logger.warning(f"OPTIMIZATION.EMA_DECAY {decay}: no {resume}; the weight average restarts from the resumed "
                       f"weights")
    else:
        logger.info(f"OPTIMIZATION.EMA_DECAY {decay}: a weight average is kept and saved to {ema_dir_of(ckpt_dir)}")
    return ema
