"""Global augmentations applied to points and boxes together (OpenPCDet's `augmentor_utils` names).

Boxes are (N, 7 + C) [x, y, z, dx, dy, dz, heading, (vx, vy)]; points (M, 3 + C). Arrays are modified
in place and returned, as in OpenPCDet. Randomness comes from `np.random` (seeded per worker).
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from pcdet_trail.utils.errors import ConfigError
from ...utils import common_utils


def random_flip_along_x(gt_boxes: np.ndarray, points: np.ndarray, return_flip: bool = False,
                        enable: Optional[bool] = None):
    """With p = 0.5 mirror across the x axis: y -> -y, heading -> -heading, vy -> -vy."""
    if enable is None:
        enable = bool(np.random.choice([False, True], replace=False, p=[0.5, 0.5]))
    if enable:
        gt_boxes[:, 1] = -gt_boxes[:, 1]
        gt_boxes[:, 6] = -gt_boxes[:, 6]
        points[:, 1] = -points[:, 1]
        if gt_boxes.shape[1] > 7:
            gt_boxes[:, 8] = -gt_boxes[:, 8]
    return (gt_boxes, points, enable) if return_flip else (gt_boxes, points)


def random_flip_along_y(gt_boxes: np.ndarray, points: np.ndarray, return_flip: bool = False,
                        enable: Optional[bool] = None):
    """With p = 0.5 mirror across the y axis: x -> -x, heading -> -(heading + pi), vx -> -vx."""
    if enable is None:
        enable = bool(np.random.choice([False, True], replace=False, p=[0.5, 0.5]))
    if enable:
        gt_boxes[:, 0] = -gt_boxes[:, 0]
        gt_boxes[:, 6] = -(gt_boxes[:, 6] + np.pi)
        points[:, 0] = -points[:, 0]
        if gt_boxes.shape[1] > 7:
            gt_boxes[:, 7] = -gt_boxes[:, 7]
    return (gt_boxes, points, enable) if return_flip else (gt_boxes, points)


def global_rotation(gt_boxes: np.ndarray, points: np.ndarray, rot_range: Sequence[float], return_rot: bool = False,
                    noise_rotation: Optional[float] = None):
    """Rotate the scene about +z by an angle uniform in `rot_range` (radians)."""
    if noise_rotation is None:
        noise_rotation = np.random.uniform(rot_range[0], rot_range[1])
    angle = np.array([noise_rotation])
    points = common_utils.rotate_points_along_z(points[np.newaxis, :, :], angle)[0]
    gt_boxes[:, 0:3] = common_utils.rotate_points_along_z(gt_boxes[np.newaxis, :, 0:3], angle)[0]
    gt_boxes[:, 6] += noise_rotation
    if gt_boxes.shape[1] > 7:
        speed = np.hstack((gt_boxes[:, 7:9], np.zeros((gt_boxes.shape[0], 1), dtype=gt_boxes.dtype)))
        gt_boxes[:, 7:9] = common_utils.rotate_points_along_z(speed[np.newaxis, :, :], angle)[0][:, 0:2]
    return (gt_boxes, points, noise_rotation) if return_rot else (gt_boxes, points)


def global_scaling(gt_boxes: np.ndarray, points: np.ndarray, scale_range: Sequence[float], return_scale: bool = False):
    """Scale xyz, box centres, sizes and speeds by a factor uniform in `scale_range`."""
    noise_scale = 1.0
    if scale_range[1] - scale_range[0] >= 1e-3:
        noise_scale = np.random.uniform(scale_range[0], scale_range[1])
        points[:, :3] *= noise_scale
        gt_boxes[:, :6] *= noise_scale
        if gt_boxes.shape[1] > 7:
            gt_boxes[:, 7:] *= noise_scale
    return (gt_boxes, points, noise_scale) if return_scale else (gt_boxes, points)


def global_translation(gt_boxes: np.ndarray, points: np.ndarray, noise_translate_std: Sequence[float],
                       return_translate: bool = False):
    """Shift the scene by a Gaussian offset with per-axis std `noise_translate_std` (3,)."""
    noise_translate = np.array([np.random.normal(0, std) for std in noise_translate_std], dtype=np.float32)
    points[:, :3] += noise_translate
    gt_boxes[:, :3] += noise_translate
    return (gt_boxes, points, noise_translate) if return_translate else (gt_boxes, points)


def check_drop_ratio(drop_ratio: float) -> float:
    if not 0.0 <= drop_ratio < 1.0:
        raise ConfigError(f"random_points_dropout: DROP_RATIO must be in [0, 1), got {drop_ratio}")
    return drop_ratio


def random_points_dropout(points: np.ndarray, drop_ratio: float) -> np.ndarray:
    """Drop each point independently with probability `drop_ratio` (boxes are unaffected)."""
    check_drop_ratio(drop_ratio)
    if drop_ratio == 0.0 or points.shape[0] == 0:
        return points
    keep = np.random.random_sample(points.shape[0]) >= drop_ratio
    return points[keep]
