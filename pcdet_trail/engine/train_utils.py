"""The training loop (OpenPCDet's `tools/train_utils/train_utils.py`): epochs, iterations, checkpoints, resume.

Faults are handled here:
* checkpoints are written atomically (`pcdet_trail.utils.checkpoint.save_checkpoint`), so a run killed at any
  moment leaves only complete `.pth` files, and `resume_from_latest` restarts from the newest one that loads;
* a non-finite loss stops the run with `NonFiniteLossError` naming the iteration, or skips the batch on every
  rank when `OPTIMIZATION.SKIP_NONFINITE_LOSS: True`.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple, Union

import torch
import tqdm
from torch.nn.utils import clip_grad_norm_

from pcdet_trail.engine import dist as dist_utils
from pcdet_trail.engine.amp import AmpContext  # noqa: F401  (also imported from here)
from pcdet_trail.engine.ema import ema_dir_of
from pcdet_trail.engine.optimization import current_lr
from pcdet_trail.utils.checkpoint import (LATEST_CKPT_NAME, CheckpointError, checkpoint_state,  # noqa: F401
                                         remove_stale_temp_files, resume_candidates, rotate_checkpoints,
                                         save_checkpoint, save_epoch_checkpoint)
from pcdet_trail.utils.common_utils import AverageMeter
from pcdet_trail.utils.errors import ConfigError, NonFiniteLossError

PathLike = Union[str, Path]


# ----------------------------------------------------------------------------------------------------------
# auto-resume (the checkpoint files themselves: pcdet_trail.utils.checkpoint)
# ----------------------------------------------------------------------------------------------------------
def resume_from_latest(model: torch.nn.Module, optimizer: Any, ckpt_dir: PathLike, to_cpu: bool = False,
                       logger: Optional[logging.Logger] = None) -> Tuple[int, int, Optional[Path]]:
    """Load the newest checkpoint of `ckpt_dir` that loads; returns (it, epoch, path) or (0, 0, None).

    A file that fails to load (corrupt, or from another cfg) is skipped with a warning naming it, and the
    next older one is tried, as OpenPCDet does. In a distributed run rank 0's candidate list is used by every
    rank, and all ranks must end on the same file.
    """
    logger = logger or logging.getLogger("pcdet_trail")
    candidates = dist_utils.all_gather_object(resume_candidates(ckpt_dir))[0]
    result: Tuple[int, int, Optional[Path]] = (0, 0, None)
    for path in candidates:
        try:
            it, epoch = load_with_optimizer(model, optimizer, path, to_cpu=to_cpu, logger=logger)
        except CheckpointError as err:  # unreadable, or of another cfg / OPTIMIZATION: say which and why
            reason = str(err).splitlines()[0] if str(err) else type(err).__name__
            logger.warning(f"auto-resume: skipping {path}: {reason}; trying the next older checkpoint")
            continue
        logger.info(f"auto-resume: continuing from {path} (epoch {epoch}, iteration {it})")
        result = (it, epoch, path)
        break
    chosen = {str(r) for r in dist_utils.all_gather_object(result[2])}
    if len(chosen) > 1:
        raise CheckpointError(f"auto-resume: the processes loaded different checkpoints ({', '.join(sorted(chosen))})")
    return result


def load_with_optimizer(model: torch.nn.Module, optimizer: Any, filename: PathLike, to_cpu: bool = False,
                        logger: Optional[logging.Logger] = None, **load_kwargs: Any) -> Tuple[int, int]:
    """`model.load_params_with_optimizer` (one-line `CheckpointError`s naming the file); returns (it, epoch) as ints."""
    it, epoch = model.load_params_with_optimizer(str(filename), to_cpu=to_cpu, optimizer=optimizer, logger=logger,
                                                 **load_kwargs)
    return int(it), int(epoch)


# ----------------------------------------------------------------------------------------------------------
# one iteration
# ----------------------------------------------------------------------------------------------------------
def _loss_terms(tb_dict: Dict[str, Any]) -> Dict[str, float]:
    """Scalar entries of a tb_dict as floats."""
    terms = {}
    for key, val in tb_dict.items():
        if isinstance(val, torch.Tensor):
            if val.numel() != 1:
                continue
            val = val.item()
        if isinstance(val, (int, float)) and not isinstance(val, bool):
            terms[key] = float(val)
    return terms


def _nonfinite_message(loss: torch.Tensor, terms: Dict[str, float], accumulated_iter: int, cur_epoch: int,
                       cur_it: int, batch: Dict[str, Any]) -> str:
    bad = [k for k, v in terms.items() if not math.isfinite(v)]
    frames = batch.get("frame_id")
    frames = list(frames)[:8] if frames is not None else []
    parts = [f"non-finite loss ({loss.item()}) at iteration {accumulated_iter} (epoch {cur_epoch}, batch {cur_it})"]
    if bad:
        parts.append("bad terms: " + ", ".join(bad))
    if frames:
        parts.append("frames: " + ", ".join(map(str, frames)))
    parts.append("set OPTIMIZATION.SKIP_NONFINITE_LOSS: True to skip such batches")
    return "; ".join(parts)


def train_step(model: torch.nn.Module, optimizer: Any, batch: Dict[str, Any], model_func: Callable,
               optim_cfg: Any, amp: AmpContext, accumulated_iter: int, cur_epoch: int, cur_it: int,
               logger: logging.Logger) -> Tuple[Optional[float], Dict[str, float], Dict[str, Any]]:
    """Forward, backward, clip, step. Returns (loss or None when the batch was skipped, terms, disp_dict)."""
    model.train()
    optimizer.zero_grad()
    with amp.autocast(model):  # low precision in the backbones only; heads and losses in float32
        loss, tb_dict, disp_dict = model_func(model, batch)
    terms = _loss_terms(tb_dict)
    finite = dist_utils.all_ranks_true(bool(torch.isfinite(loss.detach()).all()), loss.device)
    if not finite:
        message = _nonfinite_message(loss, terms, accumulated_iter, cur_epoch, cur_it, batch)
        if not optim_cfg.get("SKIP_NONFINITE_LOSS", False):
            raise NonFiniteLossError(message)
        logger.warning(message.split("; set ")[0] + " -> batch skipped (OPTIMIZATION.SKIP_NONFINITE_LOSS)")
        optimizer.zero_grad()
        return None, terms, disp_dict
    amp.scaler.scale(loss).backward()
    amp.scaler.unscale_(optimizer)
    grad_clip = optim_cfg.get("GRAD_NORM_CLIP", None)
    if grad_clip is not None:
        clip_grad_norm_(model.parameters(), float(grad_clip))
    amp.scaler.step(optimizer)
    amp.scaler.update()
    return float(loss.item()), terms, disp_dict


# ----------------------------------------------------------------------------------------------------------
# one epoch
# ----------------------------------------------------------------------------------------------------------
class TrainStats:
    """Per-iteration timings and losses of a run (rank 0); the benchmark reads the data-loading share."""

    def __init__(self) -> None:
        self.data_time, self.forward_time, self.batch_time = AverageMeter(), AverageMeter(), AverageMeter()
        self.data_times: List[float] = []  # per iteration, seconds waited for the batch
        self.batch_times: List[float] = []  # per iteration, seconds end to end
        self.skipped: List[int] = []

    def update(self, data_time: float, forward_time: float, batch_time: float) -> None:
        self.data_time.update(data_time)
        self.forward_time.update(forward_time)
        self.batch_time.update(batch_time)
        self.data_times.append(data_time)
        self.batch_times.append(batch_time)

    @property
    def data_share(self) -> float:
        return self.data_time.sum / self.batch_time.sum if self.batch_time.sum > 0 else 0.0


def _format_eta(seconds: float) -> str:
    return tqdm.tqdm.format_interval(max(seconds, 0.0))


class EpochReporter:
    """Rank 0's view of an epoch: tqdm bars, interval log lines (speed, ETA, loss terms), TensorBoard scalars,
    and the time-based `latest_model.pth`."""

    def __init__(self, stats: TrainStats, total_it: int, start_it: int, cur_epoch: int, total_epochs: int,
                 tbar: Optional[tqdm.tqdm], tb_log: Any, logger: logging.Logger, leave_pbar: bool,
                 use_logger_to_record: bool, logger_iter_interval: int, show_gpu_stat: bool):
        self.stats, self.total_it, self.start_it = stats, total_it, start_it
        self.cur_epoch, self.total_epochs = cur_epoch, total_epochs
        self.tbar, self.tb_log, self.logger = tbar, tb_log, logger
        self.use_logger, self.show_gpu_stat = use_logger_to_record, show_gpu_stat
        self.interval = max(int(logger_iter_interval), 1)
        self.pbar = tqdm.tqdm(total=total_it, initial=start_it, leave=leave_pbar, desc="train", dynamic_ncols=True)
        self.epoch_start = time.time()
        self.latest_saves = 1

    def report(self, cur_it: int, accumulated_iter: int, loss: Optional[float], lr: float, terms: Dict[str, float],
               disp_dict: Dict[str, Any], batch_size: Any, device: torch.device) -> None:
        s = self.stats
        disp = {**disp_dict, "loss": "skipped" if loss is None else f"{loss:.4g}", "lr": f"{lr:.3g}",
                "d_time": f"{s.data_time.val:.2f}({s.data_time.avg:.2f})",
                "f_time": f"{s.forward_time.val:.2f}({s.forward_time.avg:.2f})",
                "b_time": f"{s.batch_time.val:.2f}({s.batch_time.avg:.2f})"}
        self.pbar.update()
        self.pbar.set_postfix(dict(total_it=accumulated_iter, loss=disp["loss"]))
        if self.tbar is not None:
            self.tbar.set_postfix({k: v for k, v in disp.items() if k in ("loss", "lr", "d_time", "b_time")})
        if self.use_logger and (accumulated_iter % self.interval == 0 or cur_it == self.start_it
                                or cur_it + 1 == self.total_it):
            self._log_line(cur_it, accumulated_iter, {**disp, **{k: f"{v:.4g}" for k, v in terms.items()}},
                           batch_size, device)
        if self.tb_log is not None:
            self.tb_log.add_scalar("meta_data/learning_rate", lr, accumulated_iter)
            if loss is not None:
                self.tb_log.add_scalar("train/loss", loss, accumulated_iter)
                for key, val in terms.items():
                    self.tb_log.add_scalar("train/" + key, val, accumulated_iter)

    def _log_line(self, cur_it: int, accumulated_iter: int, disp: Dict[str, Any], batch_size: Any,
                  device: torch.device) -> None:
        sec_per_it = self.stats.batch_time.avg
        remaining_epoch = sec_per_it * (self.total_it - cur_it - 1)
        remaining_all = sec_per_it * ((self.total_epochs - self.cur_epoch) * self.total_it - cur_it - 1)
        disp_str = ", ".join(f"{k}={v}" for k, v in disp.items() if k != "lr")
        self.logger.info(
            f"epoch: {self.cur_epoch}/{self.total_epochs}, acc_iter={accumulated_iter}, "
            f"cur_iter={cur_it}/{self.total_it}, batch_size={batch_size}, {1.0 / max(sec_per_it, 1e-9):.2f} it/s, "
            f"ETA(epoch) {_format_eta(remaining_epoch)}, ETA(all) {_format_eta(remaining_all)}, {disp_str}, "
            f"lr={disp.get('lr')}")
        if self.show_gpu_stat and device.type == "cuda":
            self.logger.info(f"cuda memory: {torch.cuda.max_memory_allocated(device) / 2 ** 20:.0f} MiB max allocated")

    def latest_due(self, ckpt_save_time_interval: float) -> bool:
        """True once per `ckpt_save_time_interval` seconds of this epoch."""
        if (time.time() - self.epoch_start) // ckpt_save_time_interval >= self.latest_saves:
            self.latest_saves += 1
            return True
        return False

    def close(self) -> None:
        self.pbar.close()


def _next_batch(dataloader_iter: Any, train_loader: Iterable) -> Tuple[Any, Dict[str, Any]]:
    """(iterator, batch); a new iterator when the old one is exhausted."""
    try:
        return dataloader_iter, next(dataloader_iter)
    except StopIteration:
        dataloader_iter = iter(train_loader)
        return dataloader_iter, next(dataloader_iter)


@dataclass
class TrainSettings:
    """What `train_model` / `train_one_epoch` need besides the model, its data and the step counters: OpenPCDet's
    keyword arguments of `tools/train_utils/train_utils.py`, with its defaults, in one object."""
    optim_cfg: Any = field(default_factory=dict)  # cfg.OPTIMIZATION (GRAD_NORM_CLIP, WARMUP_EPOCH, ...)
    rank: int = 0
    tb_log: Any = None
    logger: Optional[logging.Logger] = None
    ckpt_save_dir: Optional[PathLike] = None
    ckpt_save_interval: int = 1
    max_ckpt_save_num: int = 50
    ckpt_save_time_interval: float = 300
    merge_all_iters_to_one_epoch: bool = False
    use_amp: bool = False
    use_logger_to_record: bool = False
    logger_iter_interval: int = 50
    show_gpu_stat: bool = False
    stats: Optional[TrainStats] = None
    ema: Any = None  # a pcdet_trail.engine.ema.WeightEMA (OPTIMIZATION.EMA_DECAY), updated after every step


_SETTING_NAMES = {f.name for f in fields(TrainSettings)}
_EPOCH_ARGS = ("tbar", "total_it_each_epoch", "dataloader_iter", "leave_pbar", "cur_epoch", "total_epochs")


def _settings_from(settings: Any, kwargs: Dict[str, Any], func: str,
                   extra: Sequence[str] = ()) -> Tuple[TrainSettings, Dict[str, Any]]:
    """(TrainSettings, the `extra` keywords): `settings` may be a TrainSettings or, as in OpenPCDet's positional
    calls, the optim_cfg; OpenPCDet-style keywords override its fields. An unknown keyword is a TypeError."""
    unknown = [k for k in kwargs if k not in _SETTING_NAMES and k not in extra]
    if unknown:
        raise TypeError(f"{func}() got an unexpected keyword argument '{unknown[0]}'")
    base = settings if isinstance(settings, TrainSettings) else TrainSettings(
        optim_cfg=settings if settings is not None else {})
    base = replace(base, **{k: v for k, v in kwargs.items() if k in _SETTING_NAMES})
    return base, {k: v for k, v in kwargs.items() if k in extra}


def train_one_epoch(model: torch.nn.Module, optimizer: Any, train_loader: Iterable, model_func: Callable,
                    lr_scheduler: Any, accumulated_iter: int, settings: Any = None, **openpcdet_kwargs: Any) -> int:
    """Run the iterations left in this epoch; returns the new `accumulated_iter`.

    `settings`: a `TrainSettings` (or OpenPCDet's positional `optim_cfg`); OpenPCDet's keywords (`rank=`,
    `tb_log=`, `ckpt_save_dir=`, ...) override its fields, and the epoch's own: `total_it_each_epoch`
    (default `len(train_loader)`), `cur_epoch`, `total_epochs`, `tbar`, `leave_pbar`, `dataloader_iter`.
    Resuming mid-epoch (from `latest_model.pth`) continues at `accumulated_iter % total_it_each_epoch`.
    """
    opts, epoch_args = _settings_from(settings, openpcdet_kwargs, "train_one_epoch", _EPOCH_ARGS)
    total_it_each_epoch = epoch_args.get("total_it_each_epoch") or len(train_loader)
    cur_epoch, total_epochs = epoch_args.get("cur_epoch", 0), epoch_args.get("total_epochs", 1)
    logger = opts.logger or logging.getLogger("pcdet_trail")
    device = next(dist_utils.unwrap_model(model).parameters()).device
    amp = AmpContext(device, opts.use_amp, opts.optim_cfg.get("LOSS_SCALE_FP16", 2.0 ** 16),
                     modules=opts.optim_cfg.get("AMP_MODULES") or None)
    dataloader_iter = epoch_args.get("dataloader_iter")
    if dataloader_iter is None or total_it_each_epoch == len(train_loader):
        dataloader_iter = iter(train_loader)
    stats = opts.stats if opts.stats is not None else TrainStats()
    start_it = accumulated_iter % total_it_each_epoch
    reporter = None
    if opts.rank == 0:
        reporter = EpochReporter(stats, total_it_each_epoch, start_it, cur_epoch, total_epochs,
                                 epoch_args.get("tbar"), opts.tb_log, logger, epoch_args.get("leave_pbar", False),
                                 opts.use_logger_to_record, opts.logger_iter_interval, opts.show_gpu_stat)
    end = time.time()
    for cur_it in range(start_it, total_it_each_epoch):
        dataloader_iter, batch = _next_batch(dataloader_iter, train_loader)
        data_timer = time.time()
        lr_scheduler.step(accumulated_iter)
        cur_lr = current_lr(optimizer)
        loss, terms, disp_dict = train_step(model, optimizer, batch, model_func, opts.optim_cfg, amp, accumulated_iter,
                                            cur_epoch, cur_it, logger)
        if loss is None:
            stats.skipped.append(accumulated_iter)
        elif opts.ema is not None:
            opts.ema.update(model)
        accumulated_iter += 1
        now = time.time()
        timings = dist_utils.average_reduce_values([data_timer - end, now - data_timer, now - end], device)
        end = now
        if reporter is None:
            continue
        stats.update(*timings)
        reporter.report(cur_it, accumulated_iter, loss, cur_lr, terms, disp_dict, batch.get("batch_size"), device)
        if opts.ckpt_save_dir is not None and reporter.latest_due(opts.ckpt_save_time_interval):
            path = save_checkpoint(checkpoint_state(model, optimizer, cur_epoch, accumulated_iter),
                                   filename=Path(opts.ckpt_save_dir) / LATEST_CKPT_NAME)
            logger.info(f"Save latest model to {path}")
    if reporter is not None:
        reporter.close()
    return accumulated_iter


# ----------------------------------------------------------------------------------------------------------
# all epochs
# ----------------------------------------------------------------------------------------------------------
def train_model(model: torch.nn.Module, optimizer: Any, train_loader: Any, model_func: Callable, lr_scheduler: Any,
                settings: Any = None, start_epoch: int = 0, total_epochs: int = 1, start_iter: int = 0, *,
                train_sampler: Any = None, lr_warmup_scheduler: Any = None, **openpcdet_kwargs: Any) -> int:
    """Train epochs `start_epoch .. total_epochs-1`; rank 0 saves `checkpoint_epoch_<n>.pth` every
    `ckpt_save_interval` epochs, keeping `max_ckpt_save_num`. Returns the final `accumulated_iter`.

    `settings`: a `TrainSettings` (or OpenPCDet's positional `optim_cfg`); OpenPCDet's keywords (`rank=`,
    `tb_log=`, `ckpt_save_dir=`, ...) override its fields, so `tools/train.py`-style calls work unchanged."""
    opts, _ = _settings_from(settings, openpcdet_kwargs, "train_model")
    if opts.ckpt_save_dir is None:
        raise TypeError("train_model() needs ckpt_save_dir (in TrainSettings or as a keyword)")
    logger = opts.logger or logging.getLogger("pcdet_trail")
    opts = replace(opts, logger=logger, ckpt_save_dir=Path(opts.ckpt_save_dir))
    accumulated_iter = int(start_iter)
    total_it_each_epoch = len(train_loader)
    if opts.merge_all_iters_to_one_epoch:
        if not hasattr(train_loader.dataset, "merge_all_iters_to_one_epoch"):
            raise ConfigError("--merge_all_iters_to_one_epoch: the dataset has no merge_all_iters_to_one_epoch()")
        train_loader.dataset.merge_all_iters_to_one_epoch(merge=True, epochs=total_epochs)
        total_it_each_epoch = len(train_loader) // max(total_epochs, 1)
    if total_it_each_epoch == 0:
        raise ConfigError("the training dataloader is empty (0 iterations per epoch): "
                          "check DATA_CONFIG and --batch_size")
    dataloader_iter = iter(train_loader) if opts.merge_all_iters_to_one_epoch else None
    hidden = {"disable": True} if opts.rank != 0 else {}  # rank 0: tqdm's default (TQDM_DISABLE=1 hides it too)
    with tqdm.trange(start_epoch, total_epochs, desc="epochs", dynamic_ncols=True, leave=(opts.rank == 0),
                     **hidden) as tbar:
        for cur_epoch in tbar:
            if train_sampler is not None and hasattr(train_sampler, "set_epoch"):
                train_sampler.set_epoch(cur_epoch)
            warming_up = lr_warmup_scheduler is not None and cur_epoch < opts.optim_cfg.get("WARMUP_EPOCH", 0)
            accumulated_iter = train_one_epoch(
                model, optimizer, train_loader, model_func, lr_warmup_scheduler if warming_up else lr_scheduler,
                accumulated_iter, opts, tbar=tbar, leave_pbar=(cur_epoch + 1 == total_epochs),
                total_it_each_epoch=total_it_each_epoch, dataloader_iter=dataloader_iter, cur_epoch=cur_epoch,
                total_epochs=total_epochs)
            trained_epoch = cur_epoch + 1
            if trained_epoch % opts.ckpt_save_interval == 0 and opts.rank == 0:
                path = save_epoch_checkpoint(model, optimizer, opts.ckpt_save_dir, trained_epoch, accumulated_iter,
                                             opts.max_ckpt_save_num)
                logger.info(f"Save checkpoint of epoch {trained_epoch} (iteration {accumulated_iter}) to {path}")
                if opts.ema is not None:
                    ema_path = opts.ema.save(ema_dir_of(opts.ckpt_save_dir), trained_epoch, accumulated_iter,
                                             opts.max_ckpt_save_num)
                    logger.info(f"Save the weight average (OPTIMIZATION.EMA_DECAY) of epoch {trained_epoch} to "
                                f"{ema_path}")
            if opts.tb_log is not None and hasattr(opts.tb_log, "flush"):
                opts.tb_log.flush()
    return accumulated_iter
