"""The per-frame info OpenPCDet's converter writes (`pcdet/datasets/waymo/waymo_utils.py::process_single_sequence`
and `generate_labels`), field by field, in its key order and with its dtypes (arrays built from Python lists,
so float64 / int64 / unicode; empty label lists give float64 arrays of shape (0,), as there).
"""
from __future__ import annotations

from typing import List, Optional

import numpy as np

from ....utils import common_utils
from . import protos
from .range_image import BadRecord

NUM_CAMERAS = 5  # image_shape_0 .. image_shape_4


def generate_labels(frame, pose: np.ndarray) -> dict:
    """`annos`: laser labels without TYPE_UNKNOWN; `gt_boxes_lidar` (N, 9) x, y, z, l, w, h, heading and the
    speed turned from the global frame into the vehicle frame by the float32 `pose`."""
    columns = {key: [] for key in ("name", "difficulty", "dimensions", "location", "heading_angles", "obj_ids",
                                   "tracking_difficulty", "num_points_in_gt", "speed_global", "accel_global")}
    for label in frame.laser_labels:
        if not 0 <= label.type < len(protos.LABEL_TYPE_NAMES):
            raise BadRecord(f"laser label '{label.id}' has type {label.type}, expected 0-4 (Label.Type)")
        box, meta = label.box, label.metadata
        columns["name"].append(protos.LABEL_TYPE_NAMES[label.type])
        columns["difficulty"].append(label.detection_difficulty_level)
        columns["dimensions"].append([box.length, box.width, box.height])
        columns["location"].append([box.center_x, box.center_y, box.center_z])
        columns["heading_angles"].append(box.heading)
        columns["obj_ids"].append(label.id)
        columns["tracking_difficulty"].append(label.tracking_difficulty_level)
        columns["num_points_in_gt"].append(label.num_lidar_points_in_box)
        columns["speed_global"].append([meta.speed_x, meta.speed_y])
        columns["accel_global"].append([meta.accel_x, meta.accel_y])
    annos = common_utils.drop_info_with_name({key: np.array(val) for key, val in columns.items()}, name="unknown")
    if len(annos["name"]) > 0:
        global_speed = np.pad(annos["speed_global"], ((0, 0), (0, 1)), mode="constant", constant_values=0)  # (N, 3)
        speed = np.dot(global_speed, np.linalg.inv(pose[:3, :3].T))[:, :2]
        annos["gt_boxes_lidar"] = np.concatenate(
            [annos["location"], annos["dimensions"], annos["heading_angles"][..., np.newaxis], speed], axis=1)
    else:
        annos["gt_boxes_lidar"] = np.zeros((0, 9))
    return annos


def image_shapes(frame) -> dict:
    """{'image_shape_j': (height, width)} of the first five camera calibrations."""
    calibrations = frame.context.camera_calibrations
    if len(calibrations) < NUM_CAMERAS:
        raise BadRecord(f"context has {len(calibrations)} camera calibrations, expected {NUM_CAMERAS}")
    return {"image_shape_%d" % j: (calibrations[j].height, calibrations[j].width) for j in range(NUM_CAMERAS)}


def frame_pose(frame) -> np.ndarray:
    """(4, 4) float32 vehicle-to-global pose, as the info stores it."""
    pose = np.array(frame.pose.transform, dtype=np.float32)
    if pose.size != 16:
        raise BadRecord(f"frame pose has {pose.size} values, expected 16")
    return pose.reshape(4, 4)


def frame_info(frame, sequence_name: str, sample_idx: int, num_points_of_each_lidar: Optional[List[int]],
               has_label: bool = True) -> dict:
    """One entry of `<sequence>.pkl`."""
    info = {"point_cloud": {"num_features": 5, "lidar_sequence": sequence_name, "sample_idx": sample_idx},
            "frame_id": sequence_name + ("_%03d" % sample_idx),
            "metadata": {"context_name": frame.context.name, "timestamp_micros": frame.timestamp_micros},
            "image": image_shapes(frame)}
    info["pose"] = frame_pose(frame)
    if has_label:
        info["annos"] = generate_labels(frame, pose=info["pose"])
    info["num_points_of_each_lidar"] = num_points_of_each_lidar
    return info
