"""Precise BatchNorm statistics: a checkpoint's running mean / var recomputed for its final weights.

Why: BatchNorm's running statistics are a moving average (OpenPCDet's backbones: momentum 0.01, about the last 100
steps) over batches seen while the weights were still changing, so at the end of a short fine-tuning they describe
earlier weights than the ones evaluated, and a weight average (`OPTIMIZATION.EMA_DECAY`) averages statistics of
many different weights. Recomputing them with the weights frozen ("precise BN", Wu & Johnson 2021, *Rethinking
"Batch" in BatchNorm*) removes that lag: every BatchNorm layer's statistics are reset and re-estimated as the
plain mean over `--passes` passes of the training loader (augmentation as in training, no gradient, no weight
change). On the label-efficiency benchmark's SECOND-tiny run (protocol v2, seed 0) this moved the moderate mAP
from 49.45 to 55.39 (BENCHMARKS.md).

The output is OpenPCDet's checkpoint dict (the input's epoch / it, the new `model_state`, no optimizer state,
`precise_bn: {passes, batches}`): `scripts/test.py --ckpt`, `--pretrained_model` and OpenPCDet read it as any
checkpoint.

    python -m pcdet_trail.tools.precise_bn --cfg_file cfgs/kitti_models/second_tiny.yaml \
        --ckpt output/.../ckpt/checkpoint_epoch_20.pth --out output/.../precise_bn/checkpoint_epoch_20.pth \
        [--passes 2] [--set DATA_CONFIG.DATA_PATH ... DATA_CONFIG.LABEL_RATIO 0.2 ...]
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Iterable, List, Optional, Sequence

import torch

from pcdet_trail.utils.errors import UsageError


def batchnorm_layers(model: torch.nn.Module) -> List[torch.nn.modules.batchnorm._BatchNorm]:
    return [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)
            and m.track_running_stats]


@torch.no_grad()
def recompute_bn_statistics(model: torch.nn.Module, loader: Iterable, passes: int = 2) -> int:
    """Reset every BatchNorm layer's statistics and re-estimate them (cumulative mean) over `passes` passes of
    `loader` in train mode; the weights are untouched. Returns the number of batches seen."""
    from pcdet_trail.models import load_data_to_device

    layers = batchnorm_layers(model)
    if not layers:
        raise UsageError("precise BN: the model has no BatchNorm layer with running statistics")
    momenta = [m.momentum for m in layers]
    for m in layers:
        m.reset_running_stats()
        m.momentum = None  # cumulative moving average: every batch weighs the same
    device = next(model.parameters()).device
    was_training, batches = model.training, 0
    model.train()
    try:
        for _ in range(passes):
            for batch in loader:
                load_data_to_device(batch, device)
                model(batch)
                batches += 1
    finally:
        for m, momentum in zip(layers, momenta):
            m.momentum = momentum
        model.train(was_training)
    if batches == 0:
        raise UsageError("precise BN: the training loader gave no batch (check DATA_CONFIG and --batch_size)")
    return batches


def precise_bn_checkpoint(cfg_file: str, ckpt: Path, out: Path, passes: int = 2, batch_size: Optional[int] = None,
                          set_cfgs: Optional[Sequence[str]] = None, seed: int = 0) -> Path:
    """Load `ckpt` into the detector of `cfg_file`, recompute its BatchNorm statistics on the training split and
    write the result to `out` (atomic)."""
    from easydict import EasyDict

    from pcdet_trail.config import cfg_from_list, cfg_from_yaml_file
    from pcdet_trail.datasets import build_dataloader
    from pcdet_trail.models import build_network
    from pcdet_trail.utils.checkpoint import load_checkpoint, save_checkpoint
    from pcdet_trail.utils.common_utils import set_random_seed

    if passes < 1:
        raise UsageError(f"--passes: expected a positive integer, got {passes}")
    if not Path(ckpt).is_file():
        raise UsageError(f"--ckpt {ckpt}: no such file")
    if not str(out).endswith(".pth"):
        raise UsageError(f"--out {out}: expected a name ending in .pth")
    cfg = cfg_from_yaml_file(cfg_file, EasyDict())
    if set_cfgs:
        cfg_from_list(list(set_cfgs), cfg)
    set_random_seed(seed)  # the loader's shuffle and augmentation draws: the same statistics every time
    batch_size = batch_size or int(cfg.OPTIMIZATION.get("BATCH_SIZE_PER_GPU", 2))
    dataset, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=batch_size, dist=False,
                                          workers=0, training=True, seed=seed)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    source = load_checkpoint(ckpt)
    model.load_params_from_file(filename=str(ckpt), logger=logging.getLogger("pcdet_trail"))
    batches = recompute_bn_statistics(model, loader, passes)
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    out.parent.mkdir(parents=True, exist_ok=True)
    return save_checkpoint({"epoch": source.get("epoch"), "it": source.get("it"), "model_state": state,
                            "optimizer_state": None, "version": source.get("version"),
                            "precise_bn": {"passes": passes, "batches": batches, "source": str(ckpt)}},
                           filename=Path(str(out)[:-len(".pth")]))


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m pcdet_trail.tools.precise_bn", description=__doc__.split("\n\n")[0])
    p.add_argument("--cfg_file", required=True)
    p.add_argument("--ckpt", required=True, type=Path, help="the checkpoint whose statistics are recomputed")
    p.add_argument("--out", required=True, type=Path, help="the checkpoint written (.pth)")
    p.add_argument("--passes", type=int, default=2, help="passes over the training split (default 2)")
    p.add_argument("--batch_size", type=int, default=None, help="default the cfg's BATCH_SIZE_PER_GPU")
    p.add_argument("--seed", type=int, default=0, help="seeds the loader's order and augmentation")
    p.add_argument("--set", dest="set_cfgs", default=None, nargs=argparse.REMAINDER)
    return p.parse_args(argv)


def main(argv: Optional[Sequence[str]] = None) -> int:
    from pcdet_trail.engine import cli

    def run() -> None:
        args = parse_args(argv)
        path = precise_bn_checkpoint(args.cfg_file, args.ckpt, args.out, args.passes, args.batch_size, args.set_cfgs,
                                     args.seed)
        print(f"precise_bn: wrote {path}")

    return cli.run_guarded(run, "precise_bn")


if __name__ == "__main__":
    sys.exit(main())
