"""Synthetic KITTI-like frames for the op benchmarks (no dataset needed).

50% ground rings from 48 downward beams of a sensor at 1.73 m (front 90 deg field of view),
30% points on the surfaces of 15 car-sized boxes, 20% uniform clutter in the KITTI range;
plus an intensity column. Columns: x, y, z, intensity (float32).
"""
from __future__ import annotations

import numpy as np

KITTI_RANGE = [0.0, -40.0, -3.0, 70.4, 40.0, 1.0]
KITTI_VOXEL = [0.05, 0.05, 0.1]


def _ground(rng: np.random.Generator, n: int) -> np.ndarray:
    elevation = np.deg2rad(rng.choice(np.linspace(-24.0, -2.0, 48), n))
    azimuth = rng.uniform(-np.pi / 4, np.pi / 4, n)
    dist = 1.73 / np.tan(-elevation)
    return np.stack([dist * np.cos(azimuth), dist * np.sin(azimuth), np.full(n, -1.73)], 1)


def _boxes(rng: np.random.Generator, n: int, num_boxes: int = 15) -> np.ndarray:
    centres = np.stack([rng.uniform(5, 65, num_boxes), rng.uniform(-30, 30, num_boxes),
                        np.full(num_boxes, -0.95)], 1)
    dims = np.array([3.9, 1.6, 1.56])
    weights = 1.0 / np.sum(centres[:, :2] ** 2, axis=1)  # density ~ 1 / r^2
    which = rng.choice(num_boxes, n, p=weights / weights.sum())
    local = rng.uniform(-0.5, 0.5, (n, 3))
    face = rng.integers(0, 3, n)
    local[np.arange(n), face] = np.sign(local[np.arange(n), face]) * 0.5  # snap to a face
    return centres[which] + local * dims


def kitti_like_points(num_points: int = 20000, seed: int = 0) -> np.ndarray:
    """(num_points, 4) float32 frame."""
    rng = np.random.default_rng(seed)
    n_ground, n_boxes = num_points // 2, (3 * num_points) // 10
    n_clutter = num_points - n_ground - n_boxes
    clutter = rng.uniform([0, -40, -3], [70.4, 40, 1], (n_clutter, 3))
    xyz = np.concatenate([_ground(rng, n_ground), _boxes(rng, n_boxes), clutter])
    xyz = xyz[rng.permutation(num_points)]
    intensity = rng.uniform(0, 1, (num_points, 1))
    return np.concatenate([xyz, intensity], 1).astype(np.float32)
