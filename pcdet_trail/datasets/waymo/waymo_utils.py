"""Readers and writers of OpenPCDet's processed Waymo layout (`pcdet/datasets/waymo/waymo_utils.py`); no TFRecord
reading.

    <root>/ImageSets/{train,val}.txt                 sequence names (a `.tfrecord` suffix is stripped)
    <root>/<tag>/<sequence>/%04d.npy                 float32 (N, 6) x, y, z, intensity, elongation, NLZ_flag
    <root>/<tag>/<sequence>/<sequence>.pkl           list of per-frame infos
"""
from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from pcdet_trail.utils.errors import DatasetError, MissingFileError
from ...utils import common_utils
from ..dataset import check_finite_points

WAYMO_CLASSES = ["Vehicle", "Pedestrian", "Sign", "Cyclist"]
NUM_POINT_COLUMNS = 6  # x, y, z, intensity, elongation, NLZ_flag


def sequence_name_from_entry(entry: str) -> str:
    """`segment-..._with_camera_labels.tfrecord` -> `segment-..._with_camera_labels`."""
    entry = entry.strip()
    return os.path.splitext(entry)[0] if entry.endswith(".tfrecord") else entry


def frame_id(sequence_name: str, sample_idx: int) -> str:
    return "%s_%03d" % (sequence_name, sample_idx)


def sequence_info_path(data_path: Path, sequence_name: str) -> Path:
    """The per-sequence pkl, trying OpenPCDet's name variants (training_/validation_/testing_ prefixes,
    without `_with_camera_labels`); the plain path when none exists."""
    plain = data_path / sequence_name / ("%s.pkl" % sequence_name)
    candidates = [plain]
    for prefix in ("training", "validation", "testing"):
        name = sequence_name.replace("segment", prefix + "_segment")
        candidates.append(data_path / name / ("%s.pkl" % name))
    name = sequence_name.replace("_with_camera_labels", "")
    candidates.append(data_path / name / ("%s.pkl" % name))
    for candidate in candidates:
        if candidate.exists():
            return candidate
    return plain


def read_split_file(split_file: Path) -> List[str]:
    if not split_file.is_file():
        raise MissingFileError(f"Waymo split list not found: {split_file} (expected ImageSets/<split>.txt "
                               f"with one sequence name per line)")
    with open(split_file, "r") as f:
        return [sequence_name_from_entry(x) for x in f.readlines() if x.strip()]


def read_points_npy(npy_file: Path) -> np.ndarray:
    """A processed frame as float32 (N, 6); checks the shape and that every value is finite."""
    if not npy_file.is_file():
        raise MissingFileError(f"Waymo point file not found: {npy_file}")
    points = np.load(npy_file)
    if points.ndim != 2 or points.shape[1] < NUM_POINT_COLUMNS:
        raise DatasetError(f"Waymo point file {npy_file}: shape {points.shape}, expected (N, {NUM_POINT_COLUMNS}) "
                           f"x, y, z, intensity, elongation, NLZ_flag")
    return check_finite_points(points.astype(np.float32, copy=False), npy_file)


def save_points_npy(points: np.ndarray, npy_file: Path) -> None:
    """Write float32 (N, 6) points atomically."""
    if points.ndim != 2 or points.shape[1] != NUM_POINT_COLUMNS:
        raise ValueError(f"Waymo points must be (N, {NUM_POINT_COLUMNS}), got {points.shape}")
    buffer = io.BytesIO()
    np.save(buffer, points.astype(np.float32))
    common_utils.atomic_write_bytes(npy_file, buffer.getvalue())


def make_annos(names: np.ndarray, boxes: np.ndarray, num_points_in_gt: np.ndarray, difficulty: np.ndarray,
               obj_ids: List[str], speed_global: np.ndarray, accel_global: Optional[np.ndarray] = None
               ) -> Dict[str, np.ndarray]:
    """The `annos` of a Waymo info; boxes (N, 9) [x, y, z, l, w, h, heading, vx, vy] in the vehicle frame.

    dtypes as OpenPCDet's converter gives them (arrays of Python floats / ints): float64 and int64.
    """
    num = len(names)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(num, 9)
    return {
        "name": np.asarray(names, dtype=str),
        "difficulty": np.asarray(difficulty, dtype=np.int64),
        "dimensions": boxes[:, 3:6].copy(),
        "location": boxes[:, 0:3].copy(),
        "heading_angles": boxes[:, 6].copy(),
        "obj_ids": np.asarray(obj_ids, dtype=str),
        "tracking_difficulty": np.zeros(num, dtype=np.int64),
        "num_points_in_gt": np.asarray(num_points_in_gt, dtype=np.int64),
        "speed_global": np.asarray(speed_global, dtype=np.float64).reshape(num, 2),
        "accel_global": (np.zeros((num, 2)) if accel_global is None
                         else np.asarray(accel_global, dtype=np.float64).reshape(num, 2)),
        "gt_boxes_lidar": boxes,
    }


def make_frame_info(sequence_name: str, sample_idx: int, pose: np.ndarray, timestamp_micros: int,
                    annos: Optional[dict], num_points_of_each_lidar: List[int],
                    image_shapes: Optional[List[tuple]] = None) -> dict:
    """One per-frame info in OpenPCDet's processed format."""
    info = {
        "point_cloud": {"num_features": 5, "lidar_sequence": sequence_name, "sample_idx": int(sample_idx)},
        "frame_id": frame_id(sequence_name, sample_idx),
        "metadata": {"context_name": sequence_name, "timestamp_micros": int(timestamp_micros)},
        "image": {"image_shape_%d" % k: shape for k, shape in enumerate(image_shapes or [(1280, 1920)] * 5)},
        "pose": np.asarray(pose, dtype=np.float32).reshape(4, 4),
        "num_points_of_each_lidar": [int(n) for n in num_points_of_each_lidar],
    }
    if annos is not None:
        info["annos"] = annos
    return info
