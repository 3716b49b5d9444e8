"""What train.py and test.py set up alike: processes and devices, per-process batch size, the output tree
`<ROOT_DIR>/output/<EXP_GROUP_PATH>/<TAG>/<extra_tag>/`, the logger and the logged arguments/cfg."""
from __future__ import annotations

import argparse
import datetime
import logging
import os
import shutil
from pathlib import Path
from typing import Any, NamedTuple, Optional, Union

import torch

from pcdet_trail.config import log_config_to_file, resolve_cfg_path
from pcdet_trail.engine import dist as dist_utils
from pcdet_trail.utils.common_utils import create_logger
from pcdet_trail.utils.errors import ConfigError, MissingFileError, UsageError

PathLike = Union[str, Path]


class RunContext(NamedTuple):
    distributed: bool
    world_size: int
    rank: int
    device: torch.device


def select_device(requested: Optional[str], local_rank: int) -> torch.device:
    """`--device` (cpu / cuda / cuda:N) or cuda:<local_rank> when CUDA is available, else cpu."""
    if requested is None:
        return dist_utils.device_for_rank(local_rank)
    try:
        device = torch.device(requested)
    except RuntimeError:
        raise UsageError(f"--device '{requested}': expected cpu, cuda or cuda:N") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise UsageError(f"--device {requested}: CUDA is not available on this machine (use --device cpu)")
        if device.index is None:
            device = torch.device("cuda", local_rank % torch.cuda.device_count())
    return device


def setup_run(args: argparse.Namespace, cfg: Any) -> RunContext:
    """Join the process group for `--launcher pytorch|slurm` (NCCL on CUDA, Gloo on CPU); sets cfg.LOCAL_RANK."""
    local_rank = dist_utils.resolve_local_rank(getattr(args, "local_rank", None))
    device = select_device(getattr(args, "device", None), local_rank)
    if args.launcher == "none":
        cfg.LOCAL_RANK = 0
        return RunContext(False, 1, 0, device)
    backend = "nccl" if device.type == "cuda" else "gloo"
    init = dist_utils.init_dist_pytorch if args.launcher == "pytorch" else dist_utils.init_dist_slurm
    world_size, rank = init(args.tcp_port, local_rank, backend=backend)
    if args.launcher == "slurm":
        device = select_device(getattr(args, "device", None), int(os.environ["LOCAL_RANK"]))
    cfg.LOCAL_RANK = rank
    return RunContext(True, world_size, rank, device)


def per_process_batch_size(batch_size: Optional[int], cfg: Any, world_size: int) -> int:
    """`--batch_size` is the total over processes (must divide evenly); default BATCH_SIZE_PER_GPU."""
    if batch_size is None:
        if "OPTIMIZATION" not in cfg or "BATCH_SIZE_PER_GPU" not in cfg.OPTIMIZATION:
            raise ConfigError("no --batch_size given and OPTIMIZATION.BATCH_SIZE_PER_GPU is missing from the cfg")
        return int(cfg.OPTIMIZATION.BATCH_SIZE_PER_GPU)
    if batch_size <= 0 or batch_size % world_size != 0:
        raise UsageError(f"--batch_size {batch_size} must be a positive multiple of the number of processes "
                         f"({world_size})")
    return batch_size // world_size


def experiment_dir(cfg: Any, args: argparse.Namespace) -> Path:
    """`--output_dir`, else `<ROOT_DIR>/output/<EXP_GROUP_PATH>/<TAG>/<extra_tag>` (OpenPCDet's tree)."""
    if getattr(args, "output_dir", None):
        return Path(args.output_dir).expanduser().resolve()
    return Path(cfg.ROOT_DIR) / "output" / cfg.EXP_GROUP_PATH / cfg.TAG / args.extra_tag


def timestamp() -> str:
    return datetime.datetime.now().strftime("%Y%m%d-%H%M%S")


def make_logger(log_file: Optional[Path], rank: int) -> logging.Logger:
    """The project logger; only rank 0 writes the log file."""
    return create_logger(log_file if rank == 0 else None, rank=rank)


def log_run_header(logger: logging.Logger, args: argparse.Namespace, cfg: Any, ctx: RunContext,
                   batch_size: int) -> None:
    logger.info("**********************Start logging**********************")
    gpu_list = os.environ.get("CUDA_VISIBLE_DEVICES", "ALL")
    logger.info(f"CUDA_VISIBLE_DEVICES={gpu_list}")
    logger.info(f"device={ctx.device}, processes={ctx.world_size}, torch threads={torch.get_num_threads()}")
    if ctx.distributed:
        logger.info(f"total_batch_size: {ctx.world_size * batch_size}")
    for key, val in vars(args).items():
        logger.info(f"{key:16} {val}")
    log_config_to_file(cfg, logger=logger)


def copy_cfg_file(cfg_file: str, output_dir: Path) -> None:
    """Keep the cfg next to the run (OpenPCDet does `cp cfg_file output_dir`)."""
    source = resolve_cfg_path(cfg_file)
    if source is not None:
        shutil.copyfile(source, output_dir / source.name)


def require_file(path: Optional[str], flag: str) -> None:
    """FileNotFoundError naming the flag when a given path is not a file."""
    if path is not None and not Path(path).is_file():
        raise MissingFileError(f"{flag} {path}: no such file")
