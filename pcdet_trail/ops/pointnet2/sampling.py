"""Furthest point sampling backends shared by `pointnet2_batch` and `pointnet2_stack`.

OpenPCDet's kernel: start at index 0; keep, per point, the float32 min squared distance to the picked
set (initialised to 1e10); each step picks the point with the largest such distance (the first one on
ties). With fewer points than `npoint` the remaining picks repeat index 0, as the kernel does.
CPU tensors run a numba loop; other devices (and CPUs without numba, see `ops._numba`) run the same
loop in torch, batched over frames, with
the coordinates stored as separate x/y/z rows (small in-place ops, no (N, 3) temporaries).
"""
from __future__ import annotations

import numpy as np
import torch

from .._numba import njit, use_kernels

_INIT_DIST = 1e10


_LANES = 16  # independent running maxima, so that the distance update loop vectorises


@njit(cache=True)
def _update_min_d2(xs: np.ndarray, ys: np.ndarray, zs: np.ndarray, min_d2: np.ndarray,
                   x0: np.float32, y0: np.float32, z0: np.float32) -> np.float32:
    """min_d2 = min(min_d2, |p - p0|^2) in float32, in place; returns the new maximum of min_d2."""
    n = xs.shape[0]
    lanes = np.full(_LANES, np.float32(-1.0), dtype=np.float32)
    body = n - n % _LANES
    for k0 in range(0, body, _LANES):
        for lane in range(_LANES):
            k = k0 + lane
            dx, dy, dz = xs[k] - x0, ys[k] - y0, zs[k] - z0
            d2 = dx * dx + dy * dy + dz * dz
            d2 = d2 if d2 < min_d2[k] else min_d2[k]
            min_d2[k] = d2
            lanes[lane] = d2 if d2 > lanes[lane] else lanes[lane]
    best = np.float32(-1.0)
    for lane in range(_LANES):
        best = lanes[lane] if lanes[lane] > best else best
    for k in range(body, n):
        dx, dy, dz = xs[k] - x0, ys[k] - y0, zs[k] - z0
        d2 = dx * dx + dy * dy + dz * dz
        d2 = d2 if d2 < min_d2[k] else min_d2[k]
        min_d2[k] = d2
        best = d2 if d2 > best else best
    return best


@njit(cache=True)
def _fps_numba(xyz: np.ndarray, npoint: int) -> np.ndarray:
    """FPS of one frame xyz (N, 3) float32 -> (npoint,) int32 indices."""
    num_points = xyz.shape[0]
    xs, ys, zs = xyz[:, 0].copy(), xyz[:, 1].copy(), xyz[:, 2].copy()
    out = np.zeros(npoint, dtype=np.int32)
    min_d2 = np.full(num_points, np.float32(_INIT_DIST), dtype=np.float32)
    last = 0
    for j in range(1, npoint):
        best = _update_min_d2(xs, ys, zs, min_d2, xs[last], ys[last], zs[last])
        for k in range(num_points):  # the first index holding the maximum
            if min_d2[k] == best:
                last = k
                break
        out[j] = last
    return out


def fps_frame_cpu(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    """FPS of one CPU frame xyz (N, 3) -> (npoint,) int32 (the torch loop when numba is missing)."""
    if not use_kernels(xyz.device):
        return fps_torch(xyz[None], int(npoint))[0]
    points = np.ascontiguousarray(xyz.detach().numpy(), dtype=np.float32)
    return torch.from_numpy(_fps_numba(points, int(npoint)))


def fps_torch(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    """FPS of frames xyz (B, N, 3) on any device -> (B, npoint) int32, one loop over the picks."""
    batch, num_points, _ = xyz.shape
    columns = xyz.detach().permute(2, 0, 1).float().contiguous()  # (3, B, N)
    min_d2 = torch.full((batch, num_points), _INIT_DIST, dtype=torch.float32, device=xyz.device)
    out = torch.zeros((batch, npoint), dtype=torch.long, device=xyz.device)
    rows = torch.arange(batch, device=xyz.device)
    last = torch.zeros(batch, dtype=torch.long, device=xyz.device)
    d2, term = torch.empty_like(min_d2), torch.empty_like(min_d2)
    for j in range(1, npoint):
        picked = columns[:, rows, last]  # (3, B)
        torch.sub(columns[0], picked[0, :, None], out=d2).mul_(d2)
        d2.add_(torch.sub(columns[1], picked[1, :, None], out=term).mul_(term))
        d2.add_(torch.sub(columns[2], picked[2, :, None], out=term).mul_(term))
        torch.minimum(min_d2, d2, out=min_d2)
        last = torch.max(min_d2, dim=1).indices  # first index of the maximum
        out[:, j] = last
    return out.int()


def check_fps_input(xyz: torch.Tensor, npoint: int, name: str = "xyz") -> None:
    """One-line ValueErrors for FPS misuse (wrong shape, negative npoint, sampling from no points)."""
    if not isinstance(xyz, torch.Tensor) or xyz.ndim != 3 or xyz.shape[2] != 3:
        shape = tuple(xyz.shape) if isinstance(xyz, torch.Tensor) else type(xyz).__name__
        raise ValueError(f"{name}: expected a tensor of shape (B, N, 3), got {shape}")
    if int(npoint) < 0:
        raise ValueError(f"npoint: expected a non-negative int, got {npoint}")
    if xyz.shape[1] == 0 and int(npoint) > 0:
        raise ValueError(f"{name}: cannot sample {npoint} points from a frame with no points")


def furthest_point_sample_batch(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    """FPS of frames xyz (B, N, 3) -> (B, npoint) int32 on xyz's device."""
    check_fps_input(xyz, npoint)
    npoint = int(npoint)
    if not use_kernels(xyz.device):
        return fps_torch(xyz, npoint)
    if xyz.shape[0] == 0:
        return torch.zeros((0, npoint), dtype=torch.int32)
    return torch.stack([fps_frame_cpu(frame, npoint) for frame in xyz])  # loop over frames only
