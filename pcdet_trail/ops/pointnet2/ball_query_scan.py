"""Ball query of many small padded frames in one numba call (PointRCNN's RoI point sets).

The semantics of `ops.neighbors.ball_query` (OpenPCDet's kernel): per centre, the first `nsample` point
indices in index order with d^2 < r^2 (float32, `dx*dx + dy*dy + dz*dz` with d = centre - point), padded
with the first one found; all 0 for an empty ball. The per-frame grid search of `ops.neighbors` collects
every point of a ball before keeping the first nsample, which is slow on RoI point sets (up to 512
copies of one point in a sparse RoI); this kernel scans each frame in index order and stops at nsample,
so it costs at most N checks per centre and suits frames of up to `SCAN_MAX_POINTS` points.
"""
from __future__ import annotations

import numpy as np
import torch

from .._numba import njit, use_kernels

SCAN_MAX_POINTS = 2048  # larger frames use the grid search of ops.neighbors


@njit(cache=True)
def _ball_query_scan(xyz: np.ndarray, new_xyz: np.ndarray, r2: np.float32, nsample: int) -> np.ndarray:
    """xyz (B, N, 3), new_xyz (B, M, 3) float32 -> idx (B, M, nsample) int32."""
    batch, num_points, num_centres = xyz.shape[0], xyz.shape[1], new_xyz.shape[1]
    idx = np.zeros((batch, num_centres, nsample), dtype=np.int32)
    for b in range(batch):
        for m in range(num_centres):
            qx, qy, qz = new_xyz[b, m, 0], new_xyz[b, m, 1], new_xyz[b, m, 2]
            found = 0
            for k in range(num_points):
                dx = qx - xyz[b, k, 0]
                dy = qy - xyz[b, k, 1]
                dz = qz - xyz[b, k, 2]
                if dx * dx + dy * dy + dz * dz < r2:
                    idx[b, m, found] = k
                    found += 1
                    if found == nsample:
                        break
            if found > 0:
                for s in range(found, nsample):
                    idx[b, m, s] = idx[b, m, 0]
    return idx


def scan_applies(xyz: torch.Tensor) -> bool:
    """Whether `ball_query_scan` serves this padded batch (CPU tensor, numba usable, small float32 frames)."""
    return (xyz.device.type == "cpu" and use_kernels(xyz.device) and xyz.dtype == torch.float32
            and xyz.shape[1] <= SCAN_MAX_POINTS)


def ball_query_scan(radius: float, nsample: int, xyz: torch.Tensor, new_xyz: torch.Tensor) -> torch.Tensor:
    """xyz (B, N, 3), new_xyz (B, M, 3) CPU float32 -> idx (B, M, nsample) int32 (see the module docstring)."""
    if nsample < 1:
        raise ValueError(f"nsample: expected a positive int, got {nsample}")
    if radius < 0:
        raise ValueError(f"radius: expected a non-negative number, got {radius}")
    points = np.ascontiguousarray(xyz.detach().numpy())
    centres = np.ascontiguousarray(new_xyz.detach().numpy(), dtype=np.float32)
    r2 = np.float32(radius) * np.float32(radius)
    return torch.from_numpy(_ball_query_scan(points, centres, r2, int(nsample)))
