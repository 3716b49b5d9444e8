"""Waymo range images to the points of OpenPCDet's processed frames, in numpy.

Follows OpenPCDet's `pcdet/datasets/waymo/waymo_utils.py::convert_range_image_to_point_cloud` and the
waymo-open-dataset code it calls (`utils/frame_utils.py::parse_range_image_and_camera_projection`,
`utils/range_image_utils.py::compute_inclination / compute_range_image_polar / compute_range_image_cartesian`,
`utils/transform_utils.py::get_rotation_matrix`), with their float32 arithmetic: per laser (sorted by name) and
return, the pixels with range > 0 in row-major order (`tf.where` + `tf.gather_nd`), row r at the r-th
inclination from the top (the calibration lists them bottom-up; uniform over [min, max] when it has none),
column w at azimuth ((W - w - 0.5) / W * 2 - 1) * pi minus the extrinsic's yaw, then the extrinsic, and for the
TOP lidar each pixel's own vehicle pose (rolling shutter) followed by the inverse frame pose.
Camera projections and segmentation labels are not decoded: no output depends on them.
"""
from __future__ import annotations

import zlib
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from google.protobuf.message import DecodeError

from . import protos

F32 = np.float32
RANGE_CHANNELS = 4  # range, intensity, elongation, is_in_nlz
POSE_CHANNELS = 6  # roll, pitch, yaw, x, y, z (vehicle to global)


class BadRecord(Exception):
    """A frame that cannot be converted; the converter names the file and the record."""


def decompress_matrix(blob: bytes, message_class, min_channels: int, what: str) -> np.ndarray:
    """zlib-compressed serialized MatrixFloat / MatrixInt32 -> array of its `shape.dims` (H, W, C)."""
    try:
        matrix = message_class.FromString(zlib.decompress(blob))
    except zlib.error as err:
        raise BadRecord(f"{what}: not zlib data ({err})") from None
    except DecodeError as err:
        raise BadRecord(f"{what}: not a serialized {message_class.DESCRIPTOR.name} ({err})") from None
    dims = [int(d) for d in matrix.shape.dims]
    data = np.array(matrix.data, dtype=F32 if message_class is protos.MatrixFloat else np.int32)
    if len(dims) != 3 or dims[2] < min_channels or int(np.prod(dims)) != data.size:
        raise BadRecord(f"{what}: shape {dims} with {data.size} values, expected [H, W, >={min_channels}]")
    return data.reshape(dims)


def parse_range_images(frame) -> Tuple[Dict[int, List[np.ndarray]], Optional[np.ndarray]]:
    """{laser name: [first return (H, W, 4), second return]} float32, and the TOP pixel pose (H, W, 6)."""
    range_images: Dict[int, List[np.ndarray]] = {}
    top_pose = None
    for laser in frame.lasers:
        name = protos.laser_name(laser.name)
        for k, ri in enumerate((laser.ri_return1, laser.ri_return2)):
            if len(ri.range_image_compressed) == 0:
                continue
            image = decompress_matrix(ri.range_image_compressed, protos.MatrixFloat, RANGE_CHANNELS,
                                      f"laser {name} return {k + 1} range image")
            range_images.setdefault(laser.name, []).append(image)
        if laser.name == protos.LASER_TOP and len(laser.ri_return1.range_image_compressed) > 0:
            if len(laser.ri_return1.range_image_pose_compressed) == 0:
                raise BadRecord("laser TOP return 1 has no range_image_pose_compressed (per-pixel pose)")
            top_pose = decompress_matrix(laser.ri_return1.range_image_pose_compressed, protos.MatrixFloat,
                                         POSE_CHANNELS, "laser TOP range image pose")
    return range_images, top_pose


def uniform_inclinations(low: float, high: float, height: int, dtype=F32) -> np.ndarray:
    """(H,) beam inclinations spread over [low, high], bottom beam first (range_image_utils.compute_inclination)."""
    low, high = dtype(low), dtype(high)
    return (dtype(0.5) + np.arange(height).astype(dtype)) / dtype(height) * (high - low) + low


def row_inclinations(calibration, height: int) -> np.ndarray:
    """(H,) float32 inclination of each range-image row, row 0 the top beam."""
    if len(calibration.beam_inclinations) == 0:
        inclinations = uniform_inclinations(calibration.beam_inclination_min, calibration.beam_inclination_max,
                                            height)
    else:
        inclinations = np.array(calibration.beam_inclinations, dtype=F32)
        if inclinations.shape[0] != height:
            raise BadRecord(f"laser {protos.laser_name(calibration.name)}: {inclinations.shape[0]} beam inclinations "
                            f"for a range image of {height} rows")
    return inclinations[::-1]


def column_azimuths(width: int, extrinsic: np.ndarray, dtype=F32) -> np.ndarray:
    """(W,) azimuth of each range-image column in the sensor frame (column 0 looks backwards, then clockwise)."""
    extrinsic = extrinsic.astype(dtype)
    az_correction = np.arctan2(extrinsic[1, 0], extrinsic[0, 0])
    ratios = (np.arange(width, 0, -1).astype(dtype) - dtype(0.5)) / dtype(width)
    return (ratios * dtype(2.0) - dtype(1.0)) * dtype(np.pi) - az_correction


def rotate(rotation: np.ndarray, points: np.ndarray) -> np.ndarray:
    """rotation (3, 3) or (N, 3, 3) times points (N, 3), the three products summed in order."""
    rows = [rotation[..., k, 0] * points[:, 0] + rotation[..., k, 1] * points[:, 1] + rotation[..., k, 2] * points[:, 2]
            for k in range(3)]
    return np.stack(rows, axis=-1)


def polar_to_vehicle(azimuth: np.ndarray, inclination: np.ndarray, ranges: np.ndarray,
                     extrinsic: np.ndarray) -> np.ndarray:
    """Per pixel (N,) azimuth, inclination, range -> (N, 3) points in the (pixel's) vehicle frame."""
    cos_incl = np.cos(inclination)
    sensor = np.stack([np.cos(azimuth) * cos_incl * ranges, np.sin(azimuth) * cos_incl * ranges,
                       np.sin(inclination) * ranges], axis=-1)
    return rotate(extrinsic[0:3, 0:3], sensor) + extrinsic[0:3, 3]


def rotation_matrices(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(N, 3, 3) = R_z(yaw) R_y(pitch) R_x(roll) (transform_utils.get_rotation_matrix), its two matrix products
    written out: the zero terms drop exactly, so this rounds as TensorFlow's matmul does."""
    cos_r, sin_r, cos_p, sin_p, cos_y, sin_y = (np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch),
                                                np.cos(yaw), np.sin(yaw))
    sp_sr, sp_cr = sin_p * sin_r, sin_p * cos_r  # R_y(pitch) R_x(roll) row 0: cos_p, sp_sr, sp_cr
    rotation = np.empty(yaw.shape + (3, 3), dtype=yaw.dtype)
    rotation[..., 0, :] = np.stack([cos_y * cos_p, cos_y * sp_sr - sin_y * cos_r, cos_y * sp_cr + sin_y * sin_r], -1)
    rotation[..., 1, :] = np.stack([sin_y * cos_p, sin_y * sp_sr + cos_y * cos_r, sin_y * sp_cr - cos_y * sin_r], -1)
    rotation[..., 2, :] = np.stack([-sin_p, cos_p * sin_r, cos_p * cos_r], -1)
    return rotation


def pixel_pose_to_frame(points: np.ndarray, pixel_pose: np.ndarray, frame_pose: np.ndarray) -> np.ndarray:
    """(N, 3) points in each pixel's vehicle frame -> the frame's vehicle frame, through the global frame."""
    rotation = rotation_matrices(pixel_pose[:, 0], pixel_pose[:, 1], pixel_pose[:, 2])  # (N, 3, 3)
    world = rotate(rotation, points) + pixel_pose[:, 3:6]
    world_to_vehicle = np.linalg.inv(frame_pose.astype(F32))
    return rotate(world_to_vehicle[0:3, 0:3], world) + world_to_vehicle[0:3, 3]


def laser_points(image: np.ndarray, calibration, pixel_pose: Optional[np.ndarray],
                 frame_pose: np.ndarray) -> np.ndarray:
    """One return of one laser: (N, 6) float32 x, y, z, intensity, elongation, NLZ flag of its pixels with
    range > 0."""
    height, width = image.shape[0:2]
    extrinsic = np.array(calibration.extrinsic.transform, dtype=np.float64)
    if extrinsic.size != 16:
        raise BadRecord(f"laser {protos.laser_name(calibration.name)}: extrinsic has {extrinsic.size} values, "
                        f"expected 16")
    extrinsic = extrinsic.reshape(4, 4).astype(F32)
    rows, cols = np.nonzero(image[..., 0] > 0)  # row-major, as tf.where
    azimuth = column_azimuths(width, extrinsic)[cols]
    inclination = row_inclinations(calibration, height)[rows]
    xyz = polar_to_vehicle(azimuth, inclination, image[rows, cols, 0], extrinsic)
    if pixel_pose is not None:
        if pixel_pose.shape[0:2] != (height, width):
            raise BadRecord(f"laser TOP: pixel pose {pixel_pose.shape[0:2]} for a range image {(height, width)}")
        xyz = pixel_pose_to_frame(xyz, pixel_pose[rows, cols], frame_pose)
    return np.concatenate([xyz, image[rows, cols, 1:4]], axis=1).astype(F32)


def frame_points(frame, use_two_returns: bool = True) -> Tuple[np.ndarray, List[int]]:
    """(N, 6) float32 x, y, z, intensity, elongation, NLZ flag of every laser and the points of each laser
    (`save_lidar_points`)."""
    range_images, top_pose = parse_range_images(frame)
    frame_pose = np.array(frame.pose.transform, dtype=np.float64)
    if frame_pose.size != 16:
        raise BadRecord(f"frame pose has {frame_pose.size} values, expected 16")
    returns: Sequence[int] = (0, 1) if use_two_returns else (0,)
    per_laser = []
    for calibration in sorted(frame.context.laser_calibrations, key=lambda c: c.name):
        images = range_images.get(calibration.name, [])
        if len(images) < len(returns):
            raise BadRecord(f"laser {protos.laser_name(calibration.name)} has {len(images)} range images, "
                            f"expected {len(returns)}")
        pose = top_pose if calibration.name == protos.LASER_TOP else None
        per_laser.append(np.concatenate([laser_points(images[k], calibration, pose, frame_pose.reshape(4, 4))
                                         for k in returns], axis=0))
    if not per_laser:
        raise BadRecord("frame has no laser calibrations")
    return np.concatenate(per_laser, axis=0), [p.shape[0] for p in per_laser]
