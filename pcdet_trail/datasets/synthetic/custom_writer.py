"""Simulated frames in OpenPCDet's custom-dataset layout, read back by `CustomDataset` like users' own data.

    <out>/points/%06d.npy          float32 (N, 4) x, y, z, intensity (vehicle frame, road at z = 0)
    <out>/labels/%06d.txt          x y z dx dy dz heading class_name, for objects hit by at least one return
    <out>/ImageSets/{train,val}.txt   even frames train, odd frames val

Each frame is an independent Waymo-like street (360 degrees, Vehicle / Pedestrian / Cyclist). With
`with_labels=False` only `points/` is written: a folder of unlabelled scans for `UNLABELED: True`.
"""
from __future__ import annotations

import io
from pathlib import Path
from typing import Optional

import numpy as np

from ...utils import common_utils
from . import scene as scene_lib, sensor, waymo_writer


def label_lines(scene: scene_lib.Scene, scan: sensor.Scan) -> str:
    """One `x y z dx dy dz heading name` line (4 decimals) per object with at least one return."""
    hits = np.bincount(scan.entity[scan.entity >= 0], minlength=len(scene.objects))
    lines = []
    for k, obj in enumerate(scene.objects):
        if hits[k] > 0:
            values = " ".join("%.4f" % v for v in obj.box[0:7])
            lines.append("%s %s\n" % (values, waymo_writer.NAME_MAP[obj.name]))
    return "".join(lines)


def write_frame(out: Path, frame_id: str, rng: np.random.Generator, lidar: sensor.LidarModel, with_labels: bool,
                car_density: float = 1.0) -> int:
    """Write one frame; returns its number of labels."""
    world, _ = waymo_writer.world_scene(rng, 1, car_density)
    scene = waymo_writer.frame_scene(world, 0.0, 0.0)
    scan = sensor.scan(lidar, np.array([0.0, 0.0, lidar.mount_height]), scene.ground_plane(),
                       scene_lib.entities(scene), rng)
    points = np.concatenate([scan.points, scan.intensity[:, None]], axis=1).astype(np.float32)  # (N, 4)
    buffer = io.BytesIO()
    np.save(buffer, points)
    common_utils.atomic_write_bytes(out / "points" / ("%s.npy" % frame_id), buffer.getvalue())
    if not with_labels:
        return 0
    text = label_lines(scene, scan)
    common_utils.atomic_write_bytes(out / "labels" / ("%s.txt" % frame_id), text.encode())
    return text.count("\n")


def write_dataset(out: Path, num_frames: int, seed: int, lidar: Optional[sensor.LidarModel] = None, log=print,
                  with_labels: bool = True, car_density: float = 1.0) -> None:
    """`num_frames` frames `%06d`; with labels also ImageSets (even ids train, odd ids val)."""
    lidar = lidar or sensor.waymo_top()
    ids = ["%06d" % i for i in range(num_frames)]
    num_labels = sum(write_frame(out, frame_id, np.random.default_rng([seed, 3, i]), lidar, with_labels,
                                 car_density) for i, frame_id in enumerate(ids))
    if with_labels:
        for split, split_ids in (("train", ids[0::2]), ("val", ids[1::2])):
            common_utils.atomic_write_bytes(out / "ImageSets" / ("%s.txt" % split),
                                            "".join(i + "\n" for i in split_ids).encode())
    log("custom: %d frames (%s) in %s" % (num_frames, "%d labels" % num_labels if with_labels else "no labels", out))
