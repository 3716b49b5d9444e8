"""torch.distributed glue for torchrun / slurm: process group, devices, SyncBN, DDP, result gathering.

Backend: NCCL when CUDA is available, Gloo otherwise (CPU training runs the same code in N processes).
Rendezvous is torchrun's env:// (MASTER_ADDR, MASTER_PORT, RANK, WORLD_SIZE, LOCAL_RANK), so multi-node runs
use torchrun's own arguments (`--nnodes`, `--node_rank`, `--rdzv_endpoint`, ...).
"""
from __future__ import annotations

import datetime
import itertools
import logging
import os
import subprocess
from typing import Any, List, Optional, Tuple

import torch
import torch.distributed as dist
import torch.nn as nn

from pcdet_trail.utils.common_utils import get_dist_info
from pcdet_trail.utils.errors import UsageError

_MISSING = object()
TORCHRUN_ENV = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")


def default_backend() -> str:
    """'nccl' on CUDA machines, 'gloo' on CPU-only ones."""
    return "nccl" if torch.cuda.is_available() else "gloo"


def resolve_local_rank(local_rank: Optional[int]) -> int:
    """`--local_rank` when given, else torchrun's LOCAL_RANK env (0 when absent)."""
    if local_rank is not None:
        return int(local_rank)
    return int(os.environ.get("LOCAL_RANK", "0"))


def device_for_rank(local_rank: int = 0) -> torch.device:
    """cuda:<local_rank % #gpus> on CUDA machines, else cpu."""
    if torch.cuda.is_available():
        return torch.device("cuda", local_rank % torch.cuda.device_count())
    return torch.device("cpu")


def _init_process_group(backend: Optional[str], local_rank: int, timeout_min: float) -> Tuple[int, int]:
    backend = backend or default_backend()
    if backend == "nccl" and not torch.cuda.is_available():
        raise UsageError("distributed backend 'nccl' needs CUDA; this machine has none (use backend 'gloo')")
    if torch.cuda.is_available():
        torch.cuda.set_device(local_rank % torch.cuda.device_count())
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, init_method="env://",
                                timeout=datetime.timedelta(minutes=timeout_min))
    return dist.get_world_size(), dist.get_rank()


def init_dist_pytorch(tcp_port: Optional[int] = None, local_rank: Optional[int] = None,
                      backend: Optional[str] = None, timeout_min: float = 30.0) -> Tuple[int, int]:
    """Join the torchrun job; returns (world_size, rank).

    OpenPCDet returns `torch.cuda.device_count()` as its first value; the world size is what its callers
    need (the total batch is divided by it) and stays right for multi-node and CPU runs. `tcp_port` is
    unused: torchrun's MASTER_PORT (random free port from dist_train.sh) is used.
    """
    missing = [k for k in TORCHRUN_ENV if k not in os.environ]
    if missing:
        raise UsageError(f"--launcher pytorch needs torchrun's environment ({', '.join(missing)} not set); "
                         f"start with scripts/dist_train.sh NGPUS ... or torchrun --nproc_per_node=N ...")
    return _init_process_group(backend, resolve_local_rank(local_rank), timeout_min)


def _slurm_master_addr() -> str:
    if "MASTER_ADDR" in os.environ:
        return os.environ["MASTER_ADDR"]
    node_list = os.environ.get("SLURM_NODELIST") or os.environ.get("SLURM_JOB_NODELIST")
    if not node_list:
        raise UsageError("--launcher slurm needs SLURM_NODELIST (run under srun) or MASTER_ADDR")
    try:
        out = subprocess.run(["scontrol", "show", "hostname", node_list], check=True, capture_output=True, text=True)
    except (OSError, subprocess.CalledProcessError) as err:
        raise UsageError(f"--launcher slurm: cannot resolve the master node from SLURM_NODELIST ({err}); "
                         f"set MASTER_ADDR") from None
    return out.stdout.split()[0]


def init_dist_slurm(tcp_port: int, local_rank: Optional[int] = None, backend: Optional[str] = None,
                    timeout_min: float = 30.0) -> Tuple[int, int]:
    """Join a job started by `srun` (one task per GPU); returns (world_size, rank)."""
    for key in ("SLURM_PROCID", "SLURM_NTASKS"):
        if key not in os.environ:
            raise UsageError(f"--launcher slurm needs {key} (start the script with srun)")
    rank, world_size = int(os.environ["SLURM_PROCID"]), int(os.environ["SLURM_NTASKS"])
    per_node = max(torch.cuda.device_count(), 1)
    os.environ.setdefault("MASTER_PORT", str(tcp_port))
    os.environ["MASTER_ADDR"] = _slurm_master_addr()
    os.environ["WORLD_SIZE"], os.environ["RANK"] = str(world_size), str(rank)
    os.environ["LOCAL_RANK"] = str(rank % per_node if local_rank is None else local_rank)
    return _init_process_group(backend, int(os.environ["LOCAL_RANK"]), timeout_min)


def is_distributed() -> bool:
    return dist.is_available() and dist.is_initialized()


def barrier() -> None:
    if is_distributed():
        dist.barrier()


def destroy_dist() -> None:
    if is_distributed():
        dist.destroy_process_group()


def all_gather_object(obj: Any) -> List[Any]:
    """Every rank's `obj`, in rank order (a 1-item list without a process group)."""
    if not is_distributed():
        return [obj]
    gathered: List[Any] = [None] * dist.get_world_size()
    dist.all_gather_object(gathered, obj)
    return gathered


def merge_results_dist(result_part: List[Any], size: int, key: Optional[str] = None) -> List[Any]:
    """Per-sample results of all ranks back in dataset order, the sampler's padding dropped.

    The test sampler hands rank r the indices r, r + W, r + 2W, ... (padded to equal length), so taking
    one item from each rank in turn restores the order, as OpenPCDet's merge_results_dist. With `key`
    (e.g. 'frame_id') duplicates are dropped by that key instead of cutting at `size`, which stays right
    when a rank skipped an unusable frame.
    """
    parts = all_gather_object(list(result_part))
    ordered = [item for items in itertools.zip_longest(*parts, fillvalue=_MISSING) for item in items
               if item is not _MISSING]
    if key is None:
        return ordered[:size]
    seen, unique = set(), []
    for item in ordered:
        if item[key] not in seen:
            seen.add(item[key])
            unique.append(item)
    return unique


def sum_dicts_dist(values: dict) -> dict:
    """Key-wise sum of a dict of numbers over ranks (recall counters)."""
    total: dict = {}
    for part in all_gather_object(dict(values)):
        for key, val in part.items():
            total[key] = total.get(key, 0) + val
    return total


def average_reduce_value(value: float) -> float:
    """Mean of a python number over ranks (timings shown on rank 0)."""
    return average_reduce_values([value])[0]


def average_reduce_values(values: List[float], device: Optional[torch.device] = None) -> List[float]:
    """Mean of each number over ranks, in one all_reduce (on `device`: CUDA for NCCL)."""
    if not is_distributed():
        return [float(v) for v in values]
    if device is None:
        nccl = dist.get_backend() == "nccl"
        device = torch.device("cuda", torch.cuda.current_device()) if nccl else torch.device("cpu")
    tensor = torch.tensor([float(v) for v in values], dtype=torch.float64, device=device)
    dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
    return (tensor / dist.get_world_size()).tolist()


def all_ranks_true(flag: bool, device: torch.device) -> bool:
    """True only if `flag` is True on every rank (keeps ranks in step when one must skip a batch)."""
    if not is_distributed():
        return bool(flag)
    tensor = torch.tensor([1 if flag else 0], dtype=torch.int32, device=device)
    dist.all_reduce(tensor, op=dist.ReduceOp.MIN)
    return bool(tensor.item())


def convert_sync_batchnorm(model: nn.Module, device: torch.device,
                           logger: Optional[logging.Logger] = None) -> nn.Module:
    """`nn.SyncBatchNorm.convert_sync_batchnorm` on CUDA; on CPU keep BatchNorm and warn.

    SyncBatchNorm's synchronised forward only runs on GPU tensors; with Gloo on CPU each process keeps its
    own batch statistics (DDP still broadcasts rank 0's running stats every step).
    """
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(model)
    (logger or logging.getLogger("pcdet_trail")).warning(
        "--sync_bn: SyncBatchNorm needs CUDA; on CPU (Gloo) BatchNorm is kept with per-process statistics")
    return model


def wrap_ddp(model: nn.Module, device: torch.device, find_unused_parameters: bool = False) -> nn.Module:
    """DistributedDataParallel on `device` (device_ids only on CUDA, as Gloo/CPU needs none)."""
    if device.type == "cuda":
        return nn.parallel.DistributedDataParallel(model, device_ids=[device.index], output_device=device.index,
                                                   find_unused_parameters=find_unused_parameters)
    return nn.parallel.DistributedDataParallel(model, find_unused_parameters=find_unused_parameters)


def unwrap_model(model: nn.Module) -> nn.Module:
    """The module inside DDP (checkpoints and loading use it)."""
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


__all__ = [
    "all_gather_object", "all_ranks_true", "average_reduce_value", "average_reduce_values", "barrier",
    "convert_sync_batchnorm",
    "default_backend", "destroy_dist", "device_for_rank", "get_dist_info", "init_dist_pytorch", "init_dist_slurm",
    "is_distributed", "merge_results_dist", "resolve_local_rank", "sum_dicts_dist", "unwrap_model", "wrap_ddp",
]
