"""Furthest point sampling backends shared by `pointnet2_batch` and `pointnet2_stack`.

OpenPCDet's kernel: start at index 0; keep, per point, the float32 min squared distance to the picked
set (initialised to 1e10); each step picks the point with the largest such distance (the first one on
ties). With fewer points than `npoint` the remaining picks repeat index 0, as the kernel does.
CPU tensors run a numba loop; other devices (and CPUs without numba, see `ops._numba`) run the same
loop in torch, batched over frames, with
the coordinates stored as separate x/y/z rows (small in-place ops, no (N, 3) temporaries).

Frames of at least `BLOCKED_MIN_POINTS` points run a blocked form of the same loop (`_fps_blocked`): the
points are ordered along a Morton curve and cut into blocks of `_BLOCK` points with their bounding boxes;
a block whose box is farther from the new pick than the block's largest min distance cannot change, so it
is skipped (float rounding is monotonic, so the box distance never exceeds a point's computed d^2; the
test keeps a 1e-4 margin besides). Every
updated distance is computed as in the plain loop and ties go to the lowest index, so the picks are the same.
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


BLOCKED_MIN_POINTS = 2048
_BLOCK = 64  # points per block of the blocked loop
_SKIP_MARGIN = np.float32(1.0001)  # the skip test holds without it; a guard against contracted arithmetic


@njit(cache=True)
def _morton_order(xyz: np.ndarray) -> np.ndarray:
    """Indices of xyz (N, 3) sorted along a 3 x 10-bit Morton curve over its bounding box."""
    num_points = xyz.shape[0]
    low, high = np.empty(3, np.float64), np.empty(3, np.float64)
    for a in range(3):
        low[a], high[a] = xyz[0, a], xyz[0, a]
    for k in range(num_points):
        for a in range(3):
            low[a] = min(low[a], xyz[k, a])
            high[a] = max(high[a], xyz[k, a])
    codes = np.empty(num_points, np.int64)
    cell = np.empty(3, np.int64)
    for k in range(num_points):
        for a in range(3):
            span = high[a] - low[a]
            cell[a] = int((xyz[k, a] - low[a]) / span * 1023.0) if span > 0 else 0
        code = 0
        for bit in range(10):
            for a in range(3):
                code |= ((cell[a] >> bit) & 1) << (3 * bit + a)
        codes[k] = code
    return np.argsort(codes, kind="mergesort")


@njit(cache=True)
def _fps_blocked(xyz: np.ndarray, npoint: int, block: int) -> np.ndarray:
    """The picks of `_fps_numba` on xyz (N, 3) float32, skipping blocks the new pick cannot change."""
    num_points = xyz.shape[0]
    out = np.zeros(npoint, dtype=np.int32)
    order = _morton_order(xyz)
    xs, ys, zs = xyz[order, 0].copy(), xyz[order, 1].copy(), xyz[order, 2].copy()  # block-contiguous
    num_blocks = (num_points + block - 1) // block
    box_lo, box_hi = np.empty((num_blocks, 3), np.float32), np.empty((num_blocks, 3), np.float32)
    block_max = np.full(num_blocks, np.float32(_INIT_DIST))  # largest min_d2 in the block
    block_arg = np.empty(num_blocks, np.int64)  # lowest original index holding it
    for b in range(num_blocks):
        s0, s1 = b * block, min(num_points, (b + 1) * block)
        box_lo[b, 0], box_lo[b, 1], box_lo[b, 2] = xs[s0:s1].min(), ys[s0:s1].min(), zs[s0:s1].min()
        box_hi[b, 0], box_hi[b, 1], box_hi[b, 2] = xs[s0:s1].max(), ys[s0:s1].max(), zs[s0:s1].max()
        block_arg[b] = order[s0:s1].min()
    min_d2 = np.full(num_points, np.float32(_INIT_DIST), dtype=np.float32)
    zero = np.float32(0.0)
    x0, y0, z0 = xyz[0, 0], xyz[0, 1], xyz[0, 2]
    for j in range(1, npoint):
        for b in range(num_blocks):
            ex = max(box_lo[b, 0] - x0, x0 - box_hi[b, 0], zero)
            ey = max(box_lo[b, 1] - y0, y0 - box_hi[b, 1], zero)
            ez = max(box_lo[b, 2] - z0, z0 - box_hi[b, 2], zero)
            if ex * ex + ey * ey + ez * ez > block_max[b] * _SKIP_MARGIN:
                continue  # every point of the block is at least as far from the pick as from the picked set
            best, best_idx = np.float32(-1.0), 0
            for s in range(b * block, min(num_points, (b + 1) * block)):
                dx, dy, dz = xs[s] - x0, ys[s] - y0, zs[s] - z0
                d2 = dx * dx + dy * dy + dz * dz
                d2 = d2 if d2 < min_d2[s] else min_d2[s]
                min_d2[s] = d2
                if d2 > best or (d2 == best and order[s] < best_idx):
                    best, best_idx = d2, order[s]
            block_max[b], block_arg[b] = best, best_idx
        best, last = np.float32(-1.0), 0
        for b in range(num_blocks):
            if block_max[b] > best or (block_max[b] == best and block_arg[b] < last):
                best, last = block_max[b], block_arg[b]
        out[j] = last
        x0, y0, z0 = xyz[last, 0], xyz[last, 1], xyz[last, 2]
    return out


def fps_frame_cpu(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    """FPS of one CPU frame xyz (N, 3) -> (npoint,) int32 (the torch loop when numba is missing)."""
    if not use_kernels(xyz.device):
        return fps_torch(xyz[None], int(npoint))[0]
    points = np.ascontiguousarray(xyz.detach().numpy(), dtype=np.float32)
    if points.shape[0] >= BLOCKED_MIN_POINTS and int(npoint) > 1:
        return torch.from_numpy(_fps_blocked(points, int(npoint), _BLOCK))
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
