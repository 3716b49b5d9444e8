"""Simulated sequences in OpenPCDet's processed Waymo layout, read back by `WaymoDataset` like real data.

Each sequence is one street; the sensor vehicle drives along its lane at 10 Hz while cars and cyclists
move along theirs and pedestrians walk. Points are in the vehicle frame (road at z = 0, LiDAR 2.1 m up),
columns x, y, z, intensity, elongation, NLZ_flag (-1). Every object within 75 m is labelled
(Vehicle / Pedestrian / Cyclist) with its speed; `num_points_in_gt` counts the returns on the object and
`difficulty` is 2 for objects mostly hidden (more than 60 % of their rays blocked, at most 20 points),
else 0 (unset, as most Waymo labels).
"""
from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import List, Optional

import numpy as np

from ...utils import common_utils
from ..waymo import waymo_utils
from . import scene as scene_lib, sensor

FRAME_DT = 0.1
LABEL_RANGE = 75.0
NAME_MAP = {"Car": "Vehicle", "Pedestrian": "Pedestrian", "Cyclist": "Cyclist"}
PROCESSED_DATA_TAG = "waymo_processed_data_v0_5_0"


def sequence_name(seed: int, index: int) -> str:
    return "segment-%08d%04d_%04d_000_%04d_000_with_camera_labels" % (seed, index, 20 * index, 20 * index + 20)


def world_scene(rng: np.random.Generator, num_frames: int, car_density: float = 1.0) -> tuple:
    """The street of a sequence and the ego speed (the speed of lane 0)."""
    speeds = [float(rng.uniform(4.0, 12.0)) for _ in range(4)]  # per lane (at most 4 lanes)
    travel = speeds[0] * FRAME_DT * num_frames
    scene_rng_state = rng.integers(0, 2 ** 31)
    scene = scene_lib.street_scene(np.random.default_rng(scene_rng_state), ground_z0=0.0, slope=0.0,
                                   x_range=(-95.0, 95.0 + travel), lane_speeds=speeds,
                                   num_pedestrians=(4, 14), num_cyclists=(1, 5),
                                   object_x_range=(-75.0, 75.0 + travel), car_density=car_density)
    return scene, speeds[0]


def frame_scene(world: scene_lib.Scene, time_s: float, ego_x: float) -> scene_lib.Scene:
    """The world at `time_s` in the vehicle frame of an ego at (ego_x, 0)."""
    scene = copy.deepcopy(world)
    for obj in scene.objects:
        obj.box[0:2] += obj.velocity * time_s
        obj.box[0] -= ego_x
    for prims in scene.statics:
        for prim in prims:
            prim.center[0] -= ego_x
    scene.objects = [obj for obj in scene.objects if np.hypot(obj.box[0], obj.box[1]) <= LABEL_RANGE]
    return scene


def frame_annos(scene: scene_lib.Scene, scan: sensor.Scan, seq_name: str) -> dict:
    num = len(scene.objects)
    boxes = np.zeros((num, 9), dtype=np.float64)
    for k, obj in enumerate(scene.objects):
        boxes[k, 0:7] = obj.box
        boxes[k, 7:9] = obj.velocity
    num_points = np.bincount(scan.entity[scan.entity >= 0], minlength=len(scan.potential))[:num]
    blocked = 1.0 - scan.visible[:num] / np.maximum(scan.potential[:num], 1)
    difficulty = np.where((blocked > 0.6) & (num_points <= 20), 2, 0)
    return waymo_utils.make_annos(
        names=np.array([NAME_MAP[obj.name] for obj in scene.objects], dtype=str), boxes=boxes,
        num_points_in_gt=num_points, difficulty=difficulty,
        obj_ids=["%s_%s" % (seq_name, obj.obj_id) for obj in scene.objects],
        speed_global=np.stack([obj.velocity for obj in scene.objects]) if num else np.zeros((0, 2)))


def write_sequence(root: Path, seq_name: str, num_frames: int, rng: np.random.Generator,
                   lidar: sensor.LidarModel, car_density: float = 1.0) -> int:
    """Write a sequence's frames and its info pkl; returns the number of labelled objects."""
    world, ego_speed = world_scene(rng, num_frames, car_density)
    seq_dir = root / PROCESSED_DATA_TAG / seq_name
    infos, num_objects = [], 0
    origin = np.array([0.0, 0.0, lidar.mount_height])
    for k in range(num_frames):
        ego_x = ego_speed * FRAME_DT * k
        scene = frame_scene(world, FRAME_DT * k, ego_x)
        scan = sensor.scan(lidar, origin, scene.ground_plane(), scene_lib.entities(scene), rng)
        points = np.concatenate([scan.points, 2.0 * scan.intensity[:, None], scan.elongation[:, None],
                                 -np.ones((scan.points.shape[0], 1))], axis=1).astype(np.float32)
        waymo_utils.save_points_npy(points, seq_dir / ("%04d.npy" % k))
        pose = np.eye(4)
        pose[0, 3] = ego_x
        annos = frame_annos(scene, scan, seq_name)
        num_objects += len(annos["name"])
        infos.append(waymo_utils.make_frame_info(seq_name, k, pose, 1_500_000_000_000_000 + 100_000 * k, annos,
                                                 [points.shape[0], 0, 0, 0, 0]))
    common_utils.atomic_pickle_dump(infos, seq_dir / ("%s.pkl" % seq_name))
    return num_objects


def write_dataset(out: Path, num_frames: int, seed: int, frames_per_sequence: int = 10,
                  lidar: Optional[sensor.LidarModel] = None, log=print, car_density: float = 1.0) -> None:
    """`num_frames` frames in sequences of `frames_per_sequence`; the last quarter of the sequences
    (at least one when there are two or more) is the val split. `car_density` scales the traffic."""
    lidar = lidar or sensor.waymo_top()
    num_sequences = max(1, math.ceil(num_frames / frames_per_sequence))
    names: List[str] = []
    num_objects = 0
    for s in range(num_sequences):
        frames = min(frames_per_sequence, num_frames - s * frames_per_sequence)
        names.append(sequence_name(seed, s))
        num_objects += write_sequence(out, names[-1], frames, np.random.default_rng([seed, 2, s]), lidar,
                                      car_density)
        log("waymo: sequence %d/%d (%d frames)" % (s + 1, num_sequences, frames))
    write_split_lists(out, names, num_frames, log)
    log("waymo: %d frames in %d sequences (%d labels) in %s" % (num_frames, num_sequences, num_objects, out))


def write_split_lists(out: Path, names: List[str], num_frames: int, log=print) -> None:
    """ImageSets/{train,val}.txt: the last quarter of the sequences (at least one of two or more) is val."""
    num_sequences = len(names)
    num_val = math.ceil(num_sequences / 4) if num_sequences >= 2 else 0
    if num_val == 0:
        log("waymo: warning: one sequence only, so ImageSets/val.txt is empty (evaluation needs a val split: "
            "use --frames_per_sequence %d or fewer)" % max(1, num_frames // 2))
    splits = {"train": names[:num_sequences - num_val], "val": names[num_sequences - num_val:]}
    for split, seq_names in splits.items():
        text = "".join("%s.tfrecord\n" % name for name in seq_names)
        common_utils.atomic_write_bytes(out / "ImageSets" / ("%s.txt" % split), text.encode())
