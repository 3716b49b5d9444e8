"""Simulated Waymo segments as raw TFRecords of Frame messages: `raw_data/<segment>.tfrecord` and
`ImageSets/{train,val}.txt`, the input of `create_waymo_infos` (which converts them as Waymo's real files).

The streets, traffic and splits are `waymo_writer`'s; each frame is encoded as Waymo does: context (name, five
camera and five laser calibrations, stats), `timestamp_micros` (the start of the TOP LiDAR's spin), the
vehicle-to-global pose (each segment lies somewhere in a tilted, rotated global frame), five zlib-compressed
range images of both returns with camera projections (all UNKNOWN) and the TOP LiDAR's per-pixel pose, camera
images (tiny PNG placeholders; Waymo's are JPEG), laser labels (vehicle-frame boxes; speed in the global frame;
`num_lidar_points_in_box` counts the points of every LiDAR and return in the box; LEVEL_2 at <= 5 points, as
Waymo's rule) and a no-label zone (points in it carry NLZ flag 1).
"""
from __future__ import annotations

import math
import zlib
from pathlib import Path
from typing import Callable, List, Tuple

import numpy as np

from ...ops.roiaware_pool3d import roiaware_pool3d_utils
from ...utils import common_utils
from ..waymo.raw import protos, tfrecord
from . import png, scene as scene_lib, waymo_raw_lidar as lidar_lib, waymo_writer

RAW_DATA_TAG = "raw_data"
LABEL_TYPES = {"Vehicle": 1, "Pedestrian": 2, "Cyclist": 4}  # Label.Type
CAMERAS = ((1, 0.0, 1280), (2, np.pi / 4, 1280), (3, -np.pi / 4, 1280), (4, np.pi / 2, 886), (5, -np.pi / 2, 886))
START_MICROS = 1_550_000_000_000_000


def context_name(sequence_name: str) -> str:
    """`segment-<name>_with_camera_labels` -> `<name>`, as Waymo names a segment's context."""
    return sequence_name.replace("segment-", "").replace("_with_camera_labels", "")


def segment_pose(rng: np.random.Generator) -> Tuple[float, float, float, np.ndarray]:
    """(roll, pitch, yaw, translation (3,)) of the street frame in the global frame."""
    return (float(rng.uniform(-0.01, 0.01)), float(rng.uniform(-0.01, 0.01)), float(rng.uniform(-np.pi, np.pi)),
            np.array([rng.uniform(-500.0, 500.0), rng.uniform(-500.0, 500.0), rng.uniform(0.0, 30.0)]))


def vehicle_pose(street: Tuple, ego_x: float) -> np.ndarray:
    """(4, 4) vehicle-to-global pose of the ego at `ego_x` along the street."""
    roll, pitch, yaw, translation = street
    pose = lidar_lib.pose_matrix(roll, pitch, yaw, translation)
    pose[0:3, 3] = translation + pose[0:3, 0:3] @ np.array([ego_x, 0.0, 0.0])
    return pose


def matrix_message(array: np.ndarray, message_class) -> bytes:
    """zlib-compressed serialized MatrixFloat / MatrixInt32 of `array`, as Waymo stores range images."""
    matrix = message_class()
    matrix.data.extend(array.ravel().tolist())
    matrix.shape.dims.extend(array.shape)
    return zlib.compress(matrix.SerializeToString())


def add_context(frame, name: str, lasers: List[lidar_lib.Laser], counts: dict) -> None:
    frame.context.name = name
    for camera, yaw, height in CAMERAS:
        calib = frame.context.camera_calibrations.add(name=camera, width=1920, height=height,
                                                      rolling_shutter_direction=2)
        calib.intrinsic.extend([2055.0, 2055.0, 960.0, height / 2.0, 0.03, -0.3, 0.0, 0.0, 0.0])
        calib.extrinsic.transform.extend(lidar_lib.pose_matrix(0.0, 0.0, yaw, (1.5, 0.0, 2.1)).ravel().tolist())
    for laser in lasers:
        calib = frame.context.laser_calibrations.add(name=laser.name)
        inclinations = laser.inclinations[::-1]  # bottom beam first, as Waymo lists them
        half_step = 0.5 * (inclinations[-1] - inclinations[0]) / max(1, len(inclinations) - 1)
        if laser.uniform:
            calib.beam_inclination_min, calib.beam_inclination_max = np.deg2rad(lidar_lib.SHORT_RANGE_INCLINATION_DEG)
        else:
            calib.beam_inclinations.extend(inclinations.tolist())
            calib.beam_inclination_min = inclinations[0] - half_step
            calib.beam_inclination_max = inclinations[-1] + half_step
        calib.extrinsic.transform.extend(laser.extrinsic.ravel().tolist())
    stats = frame.context.stats
    stats.time_of_day, stats.location, stats.weather = "Day", "location_sim", "sunny"
    for name_, label_type in LABEL_TYPES.items():
        stats.laser_object_counts.add(type=label_type, count=counts.get(name_, 0))


def add_lasers(frame, scans: List[lidar_lib.LaserScan], lasers: List[lidar_lib.Laser], street: Tuple,
               ego_x: float) -> None:
    for laser, scan in zip(lasers, scans):
        message = frame.lasers.add(name=laser.name)
        for ri, image in zip((message.ri_return1, message.ri_return2), scan.images):
            ri.range_image_compressed = matrix_message(image, protos.MatrixFloat)
            ri.camera_projection_compressed = matrix_message(np.zeros(image.shape[0:2] + (6,), np.int32),
                                                             protos.MatrixInt32)
        if laser.name == lidar_lib.TOP:
            ri_pose = np.zeros(scan.images[0].shape[0:2] + (6,), dtype=np.float32)  # (H, W, 6)
            ri_pose[..., 0:3] = street[0:3]  # roll, pitch, yaw
            origin = vehicle_pose(street, 0.0)
            ri_pose[..., 3:6] = origin[0:3, 3] + (ego_x + scan.pixel_offset)[:, None] * origin[0:3, 0]  # (W, 3)
            message.ri_return1.range_image_pose_compressed = matrix_message(ri_pose, protos.MatrixFloat)


def add_labels(frame, scene: scene_lib.Scene, points: np.ndarray, top_points: np.ndarray, pose: np.ndarray,
               sequence_name: str) -> dict:
    """Laser labels of the objects with at least one point; returns the count per class."""
    if not scene.objects:
        return {}
    boxes = np.stack([obj.box for obj in scene.objects]).astype(np.float32)
    inside = roiaware_pool3d_utils.points_in_boxes_cpu(points[:, 0:3].astype(np.float32), boxes)  # (M, N)
    inside_top = roiaware_pool3d_utils.points_in_boxes_cpu(top_points[:, 0:3].astype(np.float32), boxes)
    counts: dict = {}
    for obj, num, num_top in zip(scene.objects, inside.sum(axis=1), inside_top.sum(axis=1)):
        if num == 0:
            continue
        name = waymo_writer.NAME_MAP[obj.name]
        counts[name] = counts.get(name, 0) + 1
        label = frame.laser_labels.add(type=LABEL_TYPES[name], id="%s_%s" % (context_name(sequence_name), obj.obj_id),
                                       num_lidar_points_in_box=int(num), num_top_lidar_points_in_box=int(num_top),
                                       detection_difficulty_level=2 if num <= 5 else 0)
        x, y, z, length, width, height, heading = (float(v) for v in obj.box)
        box = label.box
        box.center_x, box.center_y, box.center_z, box.length, box.width, box.height, box.heading = (
            x, y, z, length, width, height, heading)
        speed = pose[0:3, 0:3] @ np.array([obj.velocity[0], obj.velocity[1], 0.0])  # global frame
        label.metadata.speed_x, label.metadata.speed_y, label.metadata.speed_z = (float(v) for v in speed)
        label.metadata.accel_x = label.metadata.accel_y = label.metadata.accel_z = 0.0  # constant velocities
    return counts


def add_cameras(frame, pose: np.ndarray, ego_velocity: np.ndarray, time_s: float) -> None:
    placeholder = png.encode_png(np.full((8, 12, 3), 128, dtype=np.uint8))
    for camera, _, _ in CAMERAS:
        image = frame.images.add(name=camera, image=placeholder, pose_timestamp=time_s, shutter=0.005,
                                 camera_trigger_time=time_s, camera_readout_done_time=time_s + 0.02)
        image.pose.transform.extend(pose.ravel().tolist())
        image.velocity.v_x, image.velocity.v_y, image.velocity.v_z = (float(v) for v in ego_velocity)


def nlz_rectangle(rng: np.random.Generator, scene: scene_lib.Scene) -> np.ndarray:
    """(2, 2) [[x0, y0], [x1, y1]] of a no-label zone on the right sidewalk, in the street frame."""
    x0 = float(rng.uniform(-20.0, 40.0))
    y1 = scene.road.right_edge
    return np.array([[x0, y1 - 8.0], [x0 + 15.0, y1]])


def nlz_test(rectangle: np.ndarray, ego_x: float) -> Callable[[np.ndarray], np.ndarray]:
    def inside(points: np.ndarray) -> np.ndarray:  # (N, 3) vehicle frame -> (N,) bool
        x, y = points[:, 0] + ego_x, points[:, 1]
        return (x >= rectangle[0, 0]) & (x <= rectangle[1, 0]) & (y >= rectangle[0, 1]) & (y <= rectangle[1, 1])
    return inside


def add_nlz(frame, rectangle: np.ndarray, street: Tuple) -> None:
    corners = np.array([[rectangle[i, 0], rectangle[j, 1], 0.0] for i, j in ((0, 0), (1, 0), (1, 1), (0, 1))])
    world = corners @ vehicle_pose(street, 0.0)[0:3, 0:3].T + vehicle_pose(street, 0.0)[0:3, 3]
    frame.no_label_zones.add(x=world[:, 0].tolist(), y=world[:, 1].tolist(), id="nlz_0")


def simulate_frame(world: scene_lib.Scene, street: Tuple, nlz: np.ndarray, ego_speed: float, k: int,
                   lasers: List[lidar_lib.Laser], sequence_name: str, rng: np.random.Generator
                   ) -> Tuple[object, np.ndarray]:
    """Frame `k` as a Frame message, and the (N, 6) float64 points it decodes to (lasers by name, first then
    second return)."""
    time_s, ego_x = waymo_writer.FRAME_DT * k, ego_speed * waymo_writer.FRAME_DT * k
    scene = waymo_writer.frame_scene(world, time_s, ego_x)
    entities = scene_lib.entities(scene)
    scans = [lidar_lib.scan_laser(laser, ego_speed, scene.ground_plane(), entities, nlz_test(nlz, ego_x), rng)
             for laser in lasers]
    points = np.concatenate([p for scan in scans for p in scan.points], axis=0)
    pose = vehicle_pose(street, ego_x)
    frame = protos.Frame(timestamp_micros=START_MICROS + 100_000 * k - 50_000)
    frame.pose.transform.extend(pose.ravel().tolist())
    counts = add_labels(frame, scene, points, np.concatenate(scans[0].points, axis=0), pose, sequence_name)
    add_context(frame, context_name(sequence_name), lasers, counts)
    add_lasers(frame, scans, lasers, street, ego_x)
    add_cameras(frame, pose, pose[0:3, 0:3] @ np.array([ego_speed, 0.0, 0.0]), time_s + START_MICROS * 1e-6)
    add_nlz(frame, nlz, street)
    return frame, points


def write_sequence(root: Path, sequence_name: str, num_frames: int, rng: np.random.Generator,
                   lasers: List[lidar_lib.Laser], car_density: float = 1.0) -> int:
    """Write one segment file; returns the number of labels."""
    world, ego_speed = waymo_writer.world_scene(rng, num_frames, car_density)
    street, nlz = segment_pose(rng), nlz_rectangle(rng, world)
    payloads, num_labels = [], 0
    for k in range(num_frames):
        frame, _ = simulate_frame(world, street, nlz, ego_speed, k, lasers, sequence_name, rng)
        num_labels += len(frame.laser_labels)
        payloads.append(frame.SerializeToString())
    common_utils.atomic_write_bytes(root / RAW_DATA_TAG / (sequence_name + ".tfrecord"),
                                    tfrecord.encode_records(payloads))
    return num_labels


def write_dataset(out: Path, num_frames: int, seed: int, frames_per_sequence: int = 10, azimuth_steps: int = 2048,
                  log=print, car_density: float = 1.0) -> None:
    """`num_frames` frames in segments of `frames_per_sequence`, split as `waymo_writer.write_dataset`."""
    lasers = lidar_lib.waymo_lasers(azimuth_steps)
    num_sequences = max(1, math.ceil(num_frames / frames_per_sequence))
    names, num_labels = [], 0
    for s in range(num_sequences):
        frames = min(frames_per_sequence, num_frames - s * frames_per_sequence)
        names.append(waymo_writer.sequence_name(seed, s))
        num_labels += write_sequence(out, names[-1], frames, np.random.default_rng([seed, 3, s]), lasers, car_density)
        log("waymo_raw: segment %d/%d (%d frames)" % (s + 1, num_sequences, frames))
    waymo_writer.write_split_lists(out, names, num_frames, log)
    log("waymo_raw: %d frames in %d segments (%d labels) in %s" % (num_frames, num_sequences, num_labels,
                                                                    out / RAW_DATA_TAG))
