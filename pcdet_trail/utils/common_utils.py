"""Small helpers shared by every floor (OpenPCDet's `pcdet.utils.common_utils` names)."""
from __future__ import annotations

import logging
import os
import pickle
import random
import sys
from pathlib import Path
from typing import Any, Iterable, Tuple, Union

import numpy as np
import torch

from pcdet_trail.utils.errors import UsageError

ArrayLike = Union[np.ndarray, torch.Tensor]


def check_numpy_to_torch(x: ArrayLike) -> Tuple[torch.Tensor, bool]:
    """Return `(tensor, was_numpy)` so a function can hand back the caller's type."""
    if isinstance(x, np.ndarray):
        return torch.from_numpy(x).float(), True
    return x, False


def limit_period(val: ArrayLike, offset: float = 0.5, period: float = np.pi) -> ArrayLike:
    """Wrap angles into [-offset * period, (1 - offset) * period)."""
    val_t, is_numpy = check_numpy_to_torch(val)
    ans = val_t - torch.floor(val_t / period + offset) * period
    return ans.numpy() if is_numpy else ans


def rotate_points_along_z(points: ArrayLike, angle: ArrayLike) -> ArrayLike:
    """Rotate each batch of points about +z: x' = x cos - y sin, y' = x sin + y cos.

    points: (B, N, 3 + C); angle: (B,) radians, counter-clockwise seen from above.
    """
    points_t, is_numpy = check_numpy_to_torch(points)
    angle_t, _ = check_numpy_to_torch(angle)
    cosa, sina = torch.cos(angle_t), torch.sin(angle_t)
    zeros, ones = angle_t.new_zeros(points_t.shape[0]), angle_t.new_ones(points_t.shape[0])
    rot_matrix = torch.stack(
        (cosa, sina, zeros, -sina, cosa, zeros, zeros, zeros, ones), dim=1
    ).view(-1, 3, 3).to(points_t.dtype)  # (B, 3, 3), row-vector convention
    points_rot = torch.matmul(points_t[:, :, 0:3], rot_matrix)
    points_rot = torch.cat((points_rot, points_t[:, :, 3:]), dim=-1)
    return points_rot.numpy() if is_numpy else points_rot


def mask_points_by_range(points: np.ndarray, limit_range: Iterable[float]) -> np.ndarray:
    """Boolean mask of points whose x and y lie inside the range (z is not checked, as OpenPCDet)."""
    r = np.asarray(limit_range)
    return (points[:, 0] >= r[0]) & (points[:, 0] <= r[3]) & (points[:, 1] >= r[1]) & (points[:, 1] <= r[4])


def keep_arrays_by_name(gt_names: np.ndarray, used_classes: Iterable[str]) -> np.ndarray:
    """Indices of the entries whose name is one of `used_classes`."""
    used = set(used_classes)
    return np.array([i for i, name in enumerate(gt_names) if name in used], dtype=np.int64)


def drop_info_with_name(info: dict, name: str) -> dict:
    """Copy of an annos dict without the rows called `name` (e.g. 'DontCare')."""
    keep = [i for i, x in enumerate(info["name"]) if x != name]
    return {key: np.asarray(val)[keep] for key, val in info.items()}


def get_voxel_centers(voxel_coords: torch.Tensor, downsample_times: Union[int, float, torch.Tensor],
                      voxel_size: ArrayLike, point_cloud_range: ArrayLike) -> torch.Tensor:
    """Centres in metres of voxels given as (N, 3) [z, y, x] indices."""
    voxel_centers = voxel_coords[:, [2, 1, 0]].float()  # (N, 3) x, y, z
    voxel_size_t = torch.as_tensor(np.asarray(voxel_size), dtype=torch.float32, device=voxel_coords.device)
    pc_range = torch.as_tensor(np.asarray(point_cloud_range)[0:3], dtype=torch.float32, device=voxel_coords.device)
    voxel_size_t = voxel_size_t * downsample_times
    return (voxel_centers + 0.5) * voxel_size_t + pc_range


def scatter_point_inds(indices: torch.Tensor, point_inds: torch.Tensor, shape) -> torch.Tensor:
    """Dense tensor of `shape` holding point_inds (N,) at indices (N, len(shape)), -1 elsewhere."""
    ret = torch.full(tuple(int(s) for s in shape), -1, dtype=point_inds.dtype, device=point_inds.device)
    flat = indices.reshape(-1, indices.shape[-1]).long()
    ret[tuple(flat[:, i] for i in range(flat.shape[1]))] = point_inds
    return ret


def generate_voxel2pinds(sparse_tensor) -> torch.Tensor:
    """(B, *spatial_shape) int32 table: the row of each active site of a SparseConvTensor, -1 elsewhere."""
    indices = sparse_tensor.indices.long()  # (N, 4) [b, z, y, x]
    rows = torch.arange(indices.shape[0], device=indices.device, dtype=torch.int32)
    return scatter_point_inds(indices, rows, [sparse_tensor.batch_size] + list(sparse_tensor.spatial_shape))


class _CurrentStderrHandler(logging.StreamHandler):
    """Writes to whatever `sys.stderr` is at emit time, so a swapped or closed stream is never used."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


CONSOLE_LEVEL_ENV = "PCDET_TRAIL_CONSOLE_LEVEL"


def console_level(default: int = logging.INFO) -> int:
    """The console handler's level: env PCDET_TRAIL_CONSOLE_LEVEL (a name such as WARNING, or a number) when set,
    else `default`. Lets a driver (the quickstart) keep its children's consoles short while their log files
    keep everything."""
    value = os.environ.get(CONSOLE_LEVEL_ENV, "").strip()
    if not value:
        return default
    if value.isdigit():
        return int(value)
    level = logging.getLevelName(value.upper())
    if not isinstance(level, int):
        raise UsageError(f"{CONSOLE_LEVEL_ENV}={value}: expected DEBUG, INFO, WARNING, ERROR, CRITICAL or a number")
    return level


def create_logger(log_file: Union[str, Path, None] = None, rank: int = 0,
                  log_level: int = logging.INFO) -> logging.Logger:
    """The project logger: console on rank 0 and an optional log file, no duplicate handlers.

    Env PCDET_TRAIL_CONSOLE_LEVEL raises the console's threshold only; the log file keeps `log_level`."""
    level = log_level if rank == 0 else logging.ERROR
    logger = logging.getLogger("pcdet_trail")
    logger.setLevel(level)
    logger.propagate = False
    for handler in list(logger.handlers):
        logger.removeHandler(handler)
        handler.close()
    formatter = logging.Formatter("%(asctime)s  %(levelname)5s  %(message)s")
    console = _CurrentStderrHandler()
    console.setLevel(max(level, console_level(level)))
    console.setFormatter(formatter)
    logger.addHandler(console)
    if log_file is not None:
        file_handler = logging.FileHandler(filename=str(log_file))
        file_handler.setLevel(level)
        file_handler.setFormatter(formatter)
        logger.addHandler(file_handler)
    return logger


def set_random_seed(seed: int) -> None:
    """Seed python, numpy and torch (CPU and CUDA)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.cuda.manual_seed_all(seed)


def worker_init_fn(worker_id: int, seed: int = 666) -> None:
    """Dataloader worker seeding: a distinct, reproducible stream per worker."""
    if seed is not None:
        random.seed(seed + worker_id)
        np.random.seed(seed + worker_id)
        torch.manual_seed(seed + worker_id)


def get_dist_info() -> Tuple[int, int]:
    """(rank, world_size); (0, 1) when torch.distributed is not initialised."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def atomic_write_bytes(path: Union[str, Path], data: bytes) -> None:
    """Write `data` to `path` through a temporary file and a rename, so no reader sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def atomic_pickle_dump(obj: Any, path: Union[str, Path]) -> None:
    """pickle.dump through a temporary file and a rename (info files are never half-written)."""
    atomic_write_bytes(path, pickle.dumps(obj))


class AverageMeter:
    """Running average of a scalar (for loss and timing displays)."""

    def __init__(self) -> None:
        self.val = self.avg = self.sum = 0.0
        self.count = 0

    def update(self, val: float, n: int = 1) -> None:
        self.val = val
        self.sum += val * n
        self.count += n
        self.avg = self.sum / self.count
