"""Spinning LiDAR models and the measurement model (range noise, dropout, intensity, elongation).

`hdl64e()` is KITTI-like (64 beams, +2 to -24.8 degrees, 1.73 m above the road), `waymo_top()` Waymo-like
(64 beams, +2.4 to -17.6 degrees, 360 degrees, elongation). Intensity follows the hit material's
reflectivity times a Lambertian incidence term; elongation grows at grazing incidence.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np

from . import raycast


@dataclass(frozen=True)
class LidarModel:
    elevations_deg: Tuple[float, ...]  # (B,) beam elevations, top beam first
    num_azimuth: int  # azimuth steps per revolution
    mount_height: float  # sensor height above the road
    min_range: float = 1.0
    max_range: float = 120.0
    range_noise_std: float = 0.02  # metres, along the ray (clipped at 3 sigma)
    dropout: float = 0.03  # base probability a return is lost
    intensity_noise_std: float = 0.03


def hdl64e(num_azimuth: int = 2048) -> LidarModel:
    """Velodyne HDL-64E-like: upper block +2 .. -8.33 deg, lower block -8.83 .. -24.8 deg (32 beams each)."""
    upper = np.linspace(2.0, -8.33, 32)
    lower = np.linspace(-8.83, -24.8, 32)
    return LidarModel(elevations_deg=tuple(np.concatenate([upper, lower]).tolist()), num_azimuth=num_azimuth,
                      mount_height=1.73, max_range=120.0)


def waymo_top(num_azimuth: int = 2048) -> LidarModel:
    """Waymo top-LiDAR-like: 64 beams, +2.4 .. -17.6 deg, denser near the horizon, 75 m range."""
    u = np.linspace(0.0, 1.0, 64)
    elevations = 2.4 - 20.0 * (0.6 * u + 0.4 * u ** 2)
    return LidarModel(elevations_deg=tuple(elevations.tolist()), num_azimuth=num_azimuth, mount_height=2.1,
                      max_range=75.0, dropout=0.02)


@dataclass
class Scan:
    points: np.ndarray  # (N, 3) float64, sensor-origin frame of the scene
    intensity: np.ndarray  # (N,) reflectivity-based return strength in [0, 1]
    elongation: np.ndarray  # (N,)
    entity: np.ndarray  # (N,) entity index of each point, raycast.GROUND_ENTITY for the road
    potential: np.ndarray  # (E,) rays that would hit each entity without occluders
    visible: np.ndarray  # (E,) rays whose first hit is each entity (before dropout)
    ranges: Optional[np.ndarray] = None  # (N,) measured range along each ray
    mask: Optional[np.ndarray] = None  # (B, A) rays that gave the points, which are in row-major order


def scan(model: LidarModel, origin: np.ndarray, ground: Tuple[np.ndarray, float, float],
         entities: List[List[raycast.Primitive]], rng: np.random.Generator) -> Scan:
    """One revolution: cast every ray, keep returns within range, add noise and dropout."""
    elevations = np.deg2rad(np.asarray(model.elevations_deg))
    daz = 2.0 * np.pi / model.num_azimuth
    az0 = -np.pi + rng.uniform(0.0, daz)  # random phase of the spin
    azimuths = az0 + daz * np.arange(model.num_azimuth)
    dirs = raycast.ray_directions(elevations, azimuths)  # (B, A, 3)
    hits = raycast.cast(dirs, az0, daz, origin, ground, entities, model.max_range)
    return measure(model, dirs, hits, origin, rng)


def measure(model: LidarModel, dirs: np.ndarray, hits: raycast.Hits, origin: np.ndarray,
            rng: np.random.Generator) -> Scan:
    """The returns of cast rays (B, A, 3): range window, dropout, range noise, intensity, elongation.
    `origin` is (3,) or one per ray (B, A, 3)."""
    valid = (hits.t >= model.min_range) & (hits.t <= model.max_range)
    visible = np.bincount(hits.entity[valid & (hits.entity >= 0)], minlength=len(hits.potential))
    t, cos = hits.t[valid], hits.cos_incidence[valid]
    refl, entity, ray = hits.reflectivity[valid], hits.entity[valid], dirs[valid]
    origins = np.broadcast_to(origin, dirs.shape)[valid]
    signal = refl * (0.2 + 0.8 * cos)
    p_drop = model.dropout + 0.25 * (t / model.max_range) ** 2 * (1.0 - np.clip(signal * 2.0, 0.0, 1.0))
    keep = rng.random(t.shape[0]) >= p_drop
    t, ray, signal, cos, entity, origins = t[keep], ray[keep], signal[keep], cos[keep], entity[keep], origins[keep]
    noise = np.clip(rng.normal(0.0, model.range_noise_std, size=t.shape), -3 * model.range_noise_std,
                    3 * model.range_noise_std)  # bounded: a return is never more than 3 sigma off its surface
    t_noisy = t + noise
    intensity = np.clip(signal * (1.0 + rng.normal(0.0, model.intensity_noise_std, size=t.shape)), 0.0, 1.0)
    elongation = np.clip(0.05 + 0.6 * (1.0 - cos) + rng.normal(0.0, 0.02, size=t.shape), 0.0, 1.5)
    mask = np.zeros(valid.shape, dtype=bool)
    mask[valid] = keep
    return Scan(points=ray * t_noisy[:, None] + origins, intensity=intensity, elongation=elongation,
                entity=entity, potential=hits.potential, visible=visible, ranges=t_noisy, mask=mask)
