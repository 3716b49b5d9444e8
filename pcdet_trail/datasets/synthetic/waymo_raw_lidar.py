"""Waymo's five LiDARs as range images: the TOP LiDAR (64 non-uniform beams, rolling shutter) and four
short-range ones (uniform beams, 20 m), each giving a first and a second return.

Every pixel's ray is the one Waymo's decoding assigns to it (`datasets/waymo/raw/range_image.py`, the same
azimuth / inclination / extrinsic formulas in float64), so decoding the range images gives back the
simulated points. The TOP LiDAR spins during the 0.1 s frame while the car drives on: its columns are cast in
`TOP_BLOCKS` blocks, each from where the sensor is at that block's time, and the block's vehicle pose is the
per-pixel pose Waymo stores (`range_image_pose_compressed`). Scene objects are frozen at the frame time.
Second returns are weaker echoes 0.5-3 m behind a few first returns off objects and statics (a stand-in for
the partly transparent and edge hits of real data; not ray cast).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Tuple

import numpy as np

from ..waymo.raw import range_image
from . import raycast, sensor

TOP, FRONT, SIDE_LEFT, SIDE_RIGHT, REAR = 1, 2, 3, 4, 5
TOP_BLOCKS = 16
SECOND_RETURN_RATE = 0.05
SHORT_RANGE_ROWS = 32
SHORT_RANGE_INCLINATION_DEG = (-90.0, 30.0)
NO_RETURN = -1.0  # range-image value of pixels without a return


@dataclass(frozen=True)
class Laser:
    name: int  # LaserName
    model: sensor.LidarModel  # beams (elevations top first), columns, range window and noise
    extrinsic: np.ndarray  # (4, 4) sensor to vehicle
    uniform: bool  # calibrated by inclination min / max only (short-range LiDARs)
    half_fov: float  # returns within this azimuth of the sensor's x axis (rad)

    @property
    def inclinations(self) -> np.ndarray:
        """(H,) float64 row inclinations, row 0 the top beam."""
        if self.uniform:
            low, high = np.deg2rad(SHORT_RANGE_INCLINATION_DEG)
            return range_image.uniform_inclinations(low, high, len(self.model.elevations_deg), np.float64)[::-1]
        return np.deg2rad(np.asarray(self.model.elevations_deg))


def pose_matrix(roll: float, pitch: float, yaw: float, translation) -> np.ndarray:
    """(4, 4) float64 transform with rotation R_z(yaw) R_y(pitch) R_x(roll)."""
    pose = np.eye(4)
    pose[0:3, 0:3] = range_image.rotation_matrices(*(np.array([v], dtype=np.float64) for v in (roll, pitch, yaw)))[0]
    pose[0:3, 3] = translation
    return pose


def waymo_lasers(azimuth_steps: int = 2048) -> List[Laser]:
    """TOP on the roof (slightly tilted), FRONT / SIDE_LEFT / SIDE_RIGHT / REAR on the body, facing out."""
    top = sensor.waymo_top(azimuth_steps)
    short_cols = max(64, azimuth_steps // 4)
    rows = range_image.uniform_inclinations(*np.deg2rad(SHORT_RANGE_INCLINATION_DEG), SHORT_RANGE_ROWS,
                                            np.float64)[::-1]
    lasers = [Laser(TOP, top, pose_matrix(0.0021, -0.0035, 0.0123, (1.43, 0.0, 2.184)), False, np.pi)]
    for name, yaw, xyz in ((FRONT, 0.0, (4.07, 0.0, 0.69)), (SIDE_LEFT, np.pi / 2, (3.25, 1.03, 0.98)),
                           (SIDE_RIGHT, -np.pi / 2, (3.25, -1.03, 0.98)), (REAR, np.pi, (-1.15, 0.0, 0.47))):
        model = sensor.LidarModel(elevations_deg=tuple(np.rad2deg(rows).tolist()), num_azimuth=short_cols,
                                  mount_height=xyz[2], min_range=0.3, max_range=20.0, dropout=0.02)
        lasers.append(Laser(name, model, pose_matrix(0.0, 0.0, yaw, xyz), True, np.deg2rad(100.0)))
    return lasers


def pixel_directions(laser: Laser) -> np.ndarray:
    """(H, W, 3) float64 unit ray of every pixel in the vehicle frame."""
    height, width = len(laser.model.elevations_deg), laser.model.num_azimuth
    azimuth = np.broadcast_to(range_image.column_azimuths(width, laser.extrinsic, np.float64), (height, width))
    inclination = np.broadcast_to(laser.inclinations[:, None], (height, width))
    rotation_only = laser.extrinsic.copy()
    rotation_only[0:3, 3] = 0.0
    return range_image.polar_to_vehicle(azimuth.ravel(), inclination.ravel(), np.ones(height * width),
                                        rotation_only).reshape(height, width, 3)


def column_time_offsets(width: int, blocks: int) -> np.ndarray:
    """(W,) seconds from the frame's middle at which each column is taken, constant over a block."""
    block = np.arange(width) * blocks // width  # block of each column
    return ((block + 0.5) / blocks - 0.5) * 0.1


def cast_blocks(dirs: np.ndarray, origins: List[np.ndarray], block_of_column: np.ndarray, ground,
                entities, max_range: float) -> raycast.Hits:
    """Cast the pixel rays (H, W, 3), each block of columns from its own origin (3,). Range-image columns
    run clockwise, so each block is cast reversed (`raycast.cast` wants the azimuth increasing)."""
    width = dirs.shape[1]
    daz = 2.0 * np.pi / width
    parts = []
    for b, origin in enumerate(origins):
        cols = np.nonzero(block_of_column == b)[0][::-1]  # this block, azimuth increasing
        az0 = -np.pi + (width - cols[0] - 0.5) * daz  # the vehicle-frame azimuth of its first ray
        hits = raycast.cast(np.ascontiguousarray(dirs[:, cols]), az0, daz, origin, ground, entities, max_range,
                            turn=width)
        parts.append([getattr(hits, key)[:, ::-1] for key in ("t", "cos_incidence", "reflectivity", "entity")]
                     + [hits.potential])
    merged = [np.concatenate([part[k] for part in parts], axis=1) for k in range(4)]
    return raycast.Hits(*merged, potential=np.sum([part[4] for part in parts], axis=0))


@dataclass
class LaserScan:
    images: Tuple[np.ndarray, np.ndarray]  # first, second return (H, W, 4) float32 range, intensity, elongation, NLZ
    points: Tuple[np.ndarray, np.ndarray]  # their decoded points (N_k, 6) float64, pixels in row-major order
    entity: np.ndarray  # (N_0,) entity of each first-return point (raycast.GROUND_ENTITY, NO_HIT...)
    potential: np.ndarray  # (E,) rays that would hit each entity without occluders
    visible: np.ndarray  # (E,)
    pixel_offset: np.ndarray  # (W,) float64 forward displacement (m) of the vehicle at each column


def _image(mask: np.ndarray, ranges, intensity, elongation, nlz) -> np.ndarray:
    image = np.full(mask.shape + (4,), NO_RETURN, dtype=np.float32)
    image[mask] = np.stack([ranges, intensity, elongation, nlz], axis=-1)
    return image


def _points(image: np.ndarray, dirs: np.ndarray, origins: np.ndarray) -> np.ndarray:
    """(N, 6) x, y, z (from the stored float32 ranges), intensity, elongation, NLZ flag of the pixels with a
    return, row-major."""
    mask = image[..., 0] > 0
    xyz = origins[mask] + dirs[mask] * image[mask][:, 0:1].astype(np.float64)
    return np.concatenate([xyz, image[mask][:, 1:4]], axis=1)


def scan_laser(laser: Laser, ego_speed: float, ground, entities, nlz_test, rng: np.random.Generator) -> LaserScan:
    """Both returns of one LiDAR. `nlz_test(points (N, 3)) -> (N,) bool` marks points in no-label zones."""
    dirs = pixel_directions(laser)
    height, width = dirs.shape[0:2]
    blocks = TOP_BLOCKS if laser.name == TOP else 1
    offsets = ego_speed * column_time_offsets(width, blocks)  # (W,)
    block_of_column = np.arange(width) * blocks // width
    block_origins = [laser.extrinsic[0:3, 3] + [offsets[block_of_column == b][0], 0.0, 0.0] for b in range(blocks)]
    hits = cast_blocks(dirs, block_origins, block_of_column, ground, entities, laser.model.max_range)
    sensor_azimuth = range_image.column_azimuths(width, laser.extrinsic, np.float64)
    hits.t[:, np.abs(np.arctan2(np.sin(sensor_azimuth), np.cos(sensor_azimuth))) > laser.half_fov] = np.inf
    origins = np.broadcast_to(laser.extrinsic[0:3, 3], dirs.shape) + np.stack(
        [np.broadcast_to(offsets, (height, width)), np.zeros((height, width)), np.zeros((height, width))], axis=-1)
    first = sensor.measure(laser.model, dirs, hits, origins, rng)
    nlz = np.where(nlz_test(first.points), 1.0, -1.0)
    image1 = _image(first.mask, first.ranges, 2.0 * first.intensity, first.elongation, nlz)
    echo = (rng.random(first.ranges.shape[0]) < SECOND_RETURN_RATE) & (first.entity != raycast.GROUND_ENTITY)
    ranges2 = first.ranges + rng.uniform(0.5, 3.0, size=first.ranges.shape[0])
    echo &= ranges2 <= laser.model.max_range
    mask2 = np.zeros_like(first.mask)
    mask2[first.mask] = echo
    echo_points = origins[mask2] + dirs[mask2] * ranges2[echo][:, None]
    image2 = _image(mask2, ranges2[echo], 0.6 * first.intensity[echo], np.minimum(first.elongation[echo] + 0.2, 1.5),
                    np.where(nlz_test(echo_points), 1.0, -1.0))
    return LaserScan(images=(image1, image2), points=(_points(image1, dirs, origins), _points(image2, dirs, origins)),
                     entity=first.entity, potential=first.potential, visible=first.visible, pixel_offset=offsets)
