"""The flow of scripts/train.py (OpenPCDet's tools/train.py `main`): set up, build, resume, train, evaluate."""
from __future__ import annotations

import argparse
import copy
import logging
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import torch

from pcdet_trail.datasets import build_dataloader
from pcdet_trail.engine import dist as dist_utils
from pcdet_trail.engine.amp import log_once, resolve_amp
from pcdet_trail.engine.ema import build_ema, ema_dir_of
from pcdet_trail.engine.eval_utils import repeat_eval_ckpt
from pcdet_trail.engine.experiment import (RunContext, copy_cfg_file, experiment_dir, log_run_header, make_logger,
                                           per_process_batch_size, require_file, setup_run, timestamp)
from pcdet_trail.engine.optimization import build_optimizer, build_scheduler, describe_lr_scales, freeze_zero_scaled
from pcdet_trail.engine.tb_logger import create_summary_writer
from pcdet_trail.engine.train_utils import (TrainSettings, TrainStats, load_with_optimizer, remove_stale_temp_files,
                                            resume_from_latest, train_model)
from pcdet_trail.models import build_network, model_fn_decorator
from pcdet_trail.utils.checkpoint import check_checkpoint_matches, check_pretrained_overlap
from pcdet_trail.utils.common_utils import set_random_seed
from pcdet_trail.utils.cpu_features import cap_workers, configure_threads
from pcdet_trail.utils.malloc_tuning import tune_malloc


def _loader_seed(args: argparse.Namespace) -> Optional[int]:
    """Dataloader workers' base seed: --seed, else OpenPCDet's 666 under --fix_random_seed, else none."""
    if getattr(args, "seed", None) is not None:
        return args.seed
    return 666 if args.fix_random_seed else None


def _build_data(cfg: Any, args: argparse.Namespace, ctx: RunContext, logger: logging.Logger, training: bool):
    args.workers, note = cap_workers(args.workers)
    if note:
        logger.info(note)
    return build_dataloader(
        dataset_cfg=cfg.DATA_CONFIG, class_names=cfg.CLASS_NAMES, batch_size=args.batch_size,
        dist=ctx.distributed, workers=args.workers, logger=logger, training=training,
        merge_all_iters_to_one_epoch=args.merge_all_iters_to_one_epoch if training else False,
        total_epochs=args.epochs if training else 0,
        seed=_loader_seed(args) if training else None)


def _build_model(cfg: Any, args: argparse.Namespace, ctx: RunContext, dataset: Any, logger: logging.Logger):
    model = build_network(model_cfg=cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset)
    if args.sync_bn:
        if ctx.distributed:
            model = dist_utils.convert_sync_batchnorm(model, ctx.device, logger)
        else:
            logger.warning("--sync_bn without --launcher: a single process has nothing to synchronise; BN kept")
    return model.to(ctx.device)


def _load_weights(model: torch.nn.Module, optimizer: Any, args: argparse.Namespace, ckpt_dir: Path,
                  ctx: RunContext, logger: logging.Logger) -> Tuple[int, int]:
    """--pretrained_model (non-strict), then --ckpt or auto-resume (strict + optimizer); returns (it, epoch)."""
    numpy_ok = {"allow_numpy_scalars": True} if args.allow_numpy_scalars else {}
    if args.pretrained_model is not None:
        check_pretrained_overlap(model, args.pretrained_model, args.allow_numpy_scalars)
        model.load_params_from_file(filename=args.pretrained_model, to_cpu=ctx.distributed, logger=logger, **numpy_ok)
    if args.ckpt is not None:
        check_checkpoint_matches(model, args.ckpt, what="--ckpt", allow_numpy_scalars=args.allow_numpy_scalars)
        return load_with_optimizer(model, optimizer, args.ckpt, to_cpu=ctx.distributed, logger=logger, **numpy_ok)
    it, epoch, _ = resume_from_latest(model, optimizer, ckpt_dir, to_cpu=ctx.distributed, logger=logger)
    return it, epoch


def _evaluate_after_training(model: torch.nn.Module, cfg: Any, args: argparse.Namespace, ctx: RunContext,
                             output_dir: Path, ckpt_dir: Path, logger: logging.Logger) -> Dict[str, dict]:
    logger.info(f"**********************Start evaluation {cfg.EXP_GROUP_PATH}/{cfg.TAG}({args.extra_tag})"
                f"**********************")
    test_set, test_loader, _ = _build_data(cfg, args, ctx, logger, training=False)
    eval_args = copy.copy(args)
    eval_args.start_epoch = max(args.epochs - args.num_epochs_to_eval, 0)  # only the last num_epochs_to_eval
    results = repeat_eval_ckpt(dist_utils.unwrap_model(model), test_loader, eval_args,
                               output_dir / "eval" / "eval_with_train", logger, ckpt_dir,
                               dist_test=ctx.distributed, cfg=cfg)
    if ema_dir_of(ckpt_dir).is_dir():  # OPTIMIZATION.EMA_DECAY: the weight averages, the same epochs
        logger.info(f"evaluating the weight averages of {ema_dir_of(ckpt_dir)} (OPTIMIZATION.EMA_DECAY)")
        results.update({f"ema_{k}": v for k, v in repeat_eval_ckpt(
            dist_utils.unwrap_model(model), test_loader, eval_args, output_dir / "eval" / "eval_with_train_ema",
            logger, ema_dir_of(ckpt_dir), dist_test=ctx.distributed, cfg=cfg).items()})
    logger.info(f"**********************End evaluation {cfg.EXP_GROUP_PATH}/{cfg.TAG}({args.extra_tag})"
                f"**********************")
    return results


def main(args: argparse.Namespace, cfg: Any) -> Dict[str, Any]:
    """Train as OpenPCDet's train.py; returns {'model', 'output_dir', 'accumulated_iter', 'eval', 'stats'}."""
    ctx = setup_run(args, cfg)
    args.batch_size = per_process_batch_size(args.batch_size, cfg, ctx.world_size)
    args.epochs = int(cfg.OPTIMIZATION.NUM_EPOCHS if args.epochs is None else args.epochs)
    if getattr(args, "seed", None) is not None:
        set_random_seed(args.seed + cfg.LOCAL_RANK)
    elif args.fix_random_seed:
        set_random_seed(666 + cfg.LOCAL_RANK)
    require_file(args.pretrained_model, "--pretrained_model")
    require_file(args.ckpt, "--ckpt")
    output_dir = experiment_dir(cfg, args)
    ckpt_dir = output_dir / "ckpt"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    logger = make_logger(output_dir / f"log_train_{timestamp()}.txt", ctx.rank)
    thread_note = configure_threads()[1] if ctx.device.type == "cpu" else None
    log_run_header(logger, args, cfg, ctx, args.batch_size)
    if thread_note:
        logger.info(thread_note)
    logger.info(tune_malloc())  # freed tensors' memory reused, not re-faulted every step (bit-identical)
    if ctx.rank == 0:
        copy_cfg_file(args.cfg_file, output_dir)
        for path in remove_stale_temp_files(ckpt_dir):
            logger.info(f"removed {path.name} (a checkpoint write interrupted by a kill)")
    if args.use_amp:
        log_once(logger, resolve_amp(ctx.device, True))
    tb_log = create_summary_writer(output_dir / "tensorboard") if ctx.rank == 0 else None

    train_set, train_loader, train_sampler = _build_data(cfg, args, ctx, logger, training=True)
    model = _build_model(cfg, args, ctx, train_set, logger)
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    if cfg.OPTIMIZATION.get("LR_SCALE"):
        logger.info(describe_lr_scales(optimizer))
        frozen = freeze_zero_scaled(optimizer)
        if frozen:
            logger.info(f"OPTIMIZATION.LR_SCALE: {frozen} parameter tensors at 0 x LR frozen (no gradient computed)")
    start_iter, start_epoch = _load_weights(model, optimizer, args, ckpt_dir, ctx, logger)
    ema = build_ema(model, cfg.OPTIMIZATION, ckpt_dir, start_epoch, logger) if ctx.rank == 0 else None
    model.train()  # before DDP, to support fixed parameters
    if ctx.distributed:
        model = dist_utils.wrap_ddp(model, ctx.device, cfg.OPTIMIZATION.get("FIND_UNUSED_PARAMETERS", False))
    logger.info(model)
    lr_scheduler, lr_warmup_scheduler = build_scheduler(optimizer, total_iters_each_epoch=len(train_loader),
                                                        total_epochs=args.epochs, last_epoch=start_epoch,
                                                        optim_cfg=cfg.OPTIMIZATION)
    logger.info(f"**********************Start training {cfg.EXP_GROUP_PATH}/{cfg.TAG}({args.extra_tag})"
                f"**********************")
    stats = TrainStats()
    settings = TrainSettings(
        optim_cfg=cfg.OPTIMIZATION, rank=ctx.rank, tb_log=tb_log, logger=logger, ckpt_save_dir=ckpt_dir,
        ckpt_save_interval=args.ckpt_save_interval, max_ckpt_save_num=args.max_ckpt_save_num,
        ckpt_save_time_interval=args.ckpt_save_time_interval,
        merge_all_iters_to_one_epoch=args.merge_all_iters_to_one_epoch, use_amp=args.use_amp,
        use_logger_to_record=not args.use_tqdm_to_record, logger_iter_interval=args.logger_iter_interval,
        show_gpu_stat=not args.wo_gpu_stat, stats=stats, ema=ema)
    accumulated_iter = train_model(model, optimizer, train_loader, _model_func(), lr_scheduler, settings,
                                   start_epoch=start_epoch, total_epochs=args.epochs, start_iter=start_iter,
                                   train_sampler=train_sampler, lr_warmup_scheduler=lr_warmup_scheduler)
    if tb_log is not None:
        tb_log.close()
    if getattr(train_set, "use_shared_memory", False) and hasattr(train_set, "clean_shared_memory"):
        train_set.clean_shared_memory()
    logger.info(f"**********************End training {cfg.EXP_GROUP_PATH}/{cfg.TAG}({args.extra_tag})"
                f"**********************\n\n\n")
    results = {}
    if getattr(dist_utils.unwrap_model(model), "has_predictions", True):  # False: pre-training (TrailPretrain)
        results = _evaluate_after_training(model, cfg, args, ctx, output_dir, ckpt_dir, logger)
    return {"model": model, "output_dir": output_dir, "accumulated_iter": accumulated_iter, "eval": results,
            "stats": stats}


def _model_func():
    return model_fn_decorator()
