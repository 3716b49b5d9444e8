"""The flow of scripts/test.py (OpenPCDet's tools/test.py `main`): one checkpoint, or `--eval_all` over a folder."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Dict

import numpy as np
import torch

from pcdet_trail.datasets import build_dataloader
from pcdet_trail.engine.eval_utils import epoch_id_from_ckpt, eval_single_ckpt, repeat_eval_ckpt
from pcdet_trail.engine.experiment import (experiment_dir, log_run_header, make_logger, per_process_batch_size,
                                           require_file, setup_run, timestamp)
from pcdet_trail.models import build_network
from pcdet_trail.utils.errors import MissingFileError, UsageError
from pcdet_trail.utils.malloc_tuning import tune_malloc


def eval_output_dir_for(cfg: Any, args: argparse.Namespace, output_dir: Path) -> Path:
    """`eval/epoch_<id>/<test split>/<eval_tag>` for one checkpoint, `eval/eval_all_default/<eval_tag>` for all."""
    eval_dir = output_dir / "eval"
    if args.eval_all:
        eval_dir = eval_dir / "eval_all_default"
    else:
        eval_dir = eval_dir / f"epoch_{epoch_id_from_ckpt(args.ckpt)}" / str(cfg.DATA_CONFIG.DATA_SPLIT["test"])
    return eval_dir / args.eval_tag if args.eval_tag is not None else eval_dir


def main(args: argparse.Namespace, cfg: Any) -> Dict[str, Any]:
    """Evaluate as OpenPCDet's test.py; returns {'eval': result dict or {epoch: result}, 'eval_dir'}."""
    np.random.seed(1024)
    if not args.eval_all and args.ckpt is None:
        raise UsageError("test.py needs --ckpt FILE (or --eval_all to evaluate a checkpoint folder)")
    require_file(args.ckpt if not args.eval_all else None, "--ckpt")
    require_file(args.pretrained_model, "--pretrained_model")
    ctx = setup_run(args, cfg)
    args.batch_size = per_process_batch_size(args.batch_size, cfg, ctx.world_size)
    output_dir = experiment_dir(cfg, args)
    eval_dir = eval_output_dir_for(cfg, args, output_dir)
    eval_dir.mkdir(parents=True, exist_ok=True)
    logger = make_logger(eval_dir / f"log_eval_{timestamp()}.txt", ctx.rank)
    log_run_header(logger, args, cfg, ctx, args.batch_size)
    logger.info(tune_malloc())  # freed tensors' memory reused, not re-faulted every batch (bit-identical)
    ckpt_dir = Path(args.ckpt_dir) if args.ckpt_dir is not None else output_dir / "ckpt"
    if args.eval_all and not ckpt_dir.is_dir():
        raise MissingFileError(f"--eval_all: checkpoint folder {ckpt_dir} does not exist (set --ckpt_dir)")

    test_set, test_loader, _ = build_dataloader(
        dataset_cfg=cfg.DATA_CONFIG, class_names=cfg.CLASS_NAMES, batch_size=args.batch_size,
        dist=ctx.distributed, workers=args.workers, logger=logger, training=False)
    model = build_network(model_cfg=cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=test_set).to(ctx.device)
    with torch.no_grad():
        if args.eval_all:
            results: Any = repeat_eval_ckpt(model, test_loader, args, eval_dir, logger, ckpt_dir,
                                            dist_test=ctx.distributed, cfg=cfg)
        else:
            results = eval_single_ckpt(model, test_loader, args, eval_dir, logger, epoch_id_from_ckpt(args.ckpt),
                                       dist_test=ctx.distributed, cfg=cfg)
    return {"eval": results, "eval_dir": eval_dir}
