"""Vectorised ray casting of a spinning LiDAR onto a ground plane, oriented boxes and vertical cylinders.

Rays form a (B beams, A azimuth steps) grid from one origin. Each entity (an object or a static thing
made of primitives) is tested only against the azimuth columns its bounding circle covers, so the cost
is proportional to its angular size. Per ray the nearest hit wins (occlusion).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np

GROUND_ENTITY = -1
NO_HIT = -2
_EPS = 1e-12


@dataclass
class Primitive:
    """A box (centre (3,), size (3,) dx dy dz, yaw) or a vertical cylinder (centre x y, z0, z1, radius);
    world frame. `reflectivity` in [0, 1]."""
    kind: str
    center: np.ndarray
    size: np.ndarray
    yaw: float
    reflectivity: float


@dataclass
class Hits:
    t: np.ndarray  # (B, A) range along each unit ray, inf where nothing is hit
    cos_incidence: np.ndarray  # (B, A) |normal . ray|
    reflectivity: np.ndarray  # (B, A)
    entity: np.ndarray  # (B, A) int32 entity index, GROUND_ENTITY or NO_HIT
    potential: np.ndarray  # (E,) rays that would hit each entity without occluders


def ray_directions(elevations: np.ndarray, azimuths: np.ndarray) -> np.ndarray:
    """Unit rays (B, A, 3) for beam elevations (B,) and azimuths (A,) in radians (x forward, y left)."""
    cos_e, sin_e = np.cos(elevations)[:, None], np.sin(elevations)[:, None]
    return np.stack((cos_e * np.cos(azimuths)[None], cos_e * np.sin(azimuths)[None],
                     np.broadcast_to(sin_e, (len(elevations), len(azimuths)))), axis=-1)


def ground_hit(dirs: np.ndarray, origin: np.ndarray, normal: np.ndarray, offset: float
               ) -> Tuple[np.ndarray, np.ndarray]:
    """Plane normal . p + offset = 0: (t, cos) per ray, t = inf for rays not going down to it."""
    denom = dirs[..., 0] * normal[0] + dirs[..., 1] * normal[1] + dirs[..., 2] * normal[2]  # (B, A), no BLAS
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -(float(np.dot(normal, origin)) + offset) / denom
    t = np.where((denom < -_EPS) & (t > 0), t, np.inf)
    return t, np.abs(denom)


def box_hit(dirs: np.ndarray, origin: np.ndarray, prim: Primitive) -> Tuple[np.ndarray, np.ndarray]:
    """Slab test in the box frame: (t, cos) per ray (..., 3); rays starting inside the box do not hit."""
    cos_y, sin_y = np.cos(prim.yaw), np.sin(prim.yaw)
    rel = origin - prim.center
    o_local = (cos_y * rel[0] + sin_y * rel[1], -sin_y * rel[0] + cos_y * rel[1], rel[2])  # world -> box
    d_local = (cos_y * dirs[..., 0] + sin_y * dirs[..., 1], -sin_y * dirs[..., 0] + cos_y * dirs[..., 1],
               dirs[..., 2])
    t_near = t_far = cos = None
    for axis in range(3):
        d = d_local[axis]
        inv = 1.0 / np.where(np.abs(d) < _EPS, _EPS, d)
        half = prim.size[axis] / 2.0
        t1, t2 = (-half - o_local[axis]) * inv, (half - o_local[axis]) * inv
        t_lo, t_hi = np.minimum(t1, t2), np.maximum(t1, t2)
        if t_near is None:
            t_near, t_far, cos = t_lo, t_hi, np.abs(d)
            continue
        entry = t_lo > t_near
        cos = np.where(entry, np.abs(d), cos)
        t_near = np.maximum(t_near, t_lo)
        t_far = np.minimum(t_far, t_hi)
    hit = (t_near <= t_far) & (t_near > 0)
    return np.where(hit, t_near, np.inf), cos


def cylinder_hit(dirs: np.ndarray, origin: np.ndarray, prim: Primitive) -> Tuple[np.ndarray, np.ndarray]:
    """Vertical cylinder (side and both caps): (t, cos) per ray (..., 3)."""
    radius, (z0, z1) = prim.size[0], (prim.size[1], prim.size[2])
    cx, cy = prim.center[0] - origin[0], prim.center[1] - origin[1]
    z0, z1 = z0 - origin[2], z1 - origin[2]
    dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    a = np.maximum(dx * dx + dy * dy, _EPS)
    b = -2.0 * (dx * cx + dy * cy)
    c = cx * cx + cy * cy - radius * radius
    disc = b * b - 4.0 * a * c
    with np.errstate(invalid="ignore"):
        t_side = (-b - np.sqrt(disc)) / (2.0 * a)
    z_side = t_side * dz
    side_ok = (disc >= 0) & (t_side > 0) & (z_side >= z0) & (z_side <= z1)
    t = np.where(side_ok, t_side, np.inf)
    px, py = t_side * dx - cx, t_side * dy - cy
    cos = np.abs(px * dx + py * dy) / radius
    dz_safe = np.where(np.abs(dz) < _EPS, _EPS, dz)
    for z_cap in (z0, z1):
        t_cap = z_cap / dz_safe
        qx, qy = t_cap * dx - cx, t_cap * dy - cy
        cap_ok = (t_cap > 0) & (qx * qx + qy * qy <= radius * radius) & (t_cap < t)
        t = np.where(cap_ok, t_cap, t)
        cos = np.where(cap_ok, np.abs(dz), cos)
    return t, cos


def azimuth_columns(prims: Sequence[Primitive], origin: np.ndarray, az0: float, daz: float,
                    num_az: int, max_range: float, turn: Optional[int] = None) -> np.ndarray:
    """Azimuth column indices whose rays may reach any of the primitives (empty when out of range).

    `turn`: columns in a full revolution when the `num_az` columns are only a window of it (default: the same)."""
    turn = turn or num_az
    centers = np.array([p.center[:2] for p in prims]) - origin[:2]  # (P, 2)
    radii = np.array([np.hypot(p.size[0], p.size[1]) / 2 if p.kind == "box" else p.size[0] for p in prims])
    centre = centers.mean(axis=0)
    reach = (np.linalg.norm(centers - centre, axis=1) + radii).max()  # bounding circle of the entity
    dist = np.linalg.norm(centre)
    if dist - reach > max_range:
        return np.zeros(0, dtype=np.int64)
    if dist <= reach:
        return np.arange(num_az)
    alpha, beta = np.arctan2(centre[1], centre[0]), np.arcsin(reach / dist)
    first = int(np.floor((alpha - beta - az0) / daz)) - 1
    last = int(np.ceil((alpha + beta - az0) / daz)) + 1
    if last - first + 1 >= turn:
        return np.arange(num_az)
    columns = np.arange(first, last + 1) % turn
    return columns[columns < num_az]


def _entity_hit(dirs: np.ndarray, origin: np.ndarray, prims: Sequence[Primitive]):
    """Nearest hit over an entity's primitives on a ray subgrid: (t, cos, reflectivity)."""
    best_t = np.full(dirs.shape[:-1], np.inf)
    best_cos, best_refl = np.zeros_like(best_t), np.zeros_like(best_t)
    for prim in prims:
        t, cos = (box_hit if prim.kind == "box" else cylinder_hit)(dirs, origin, prim)
        closer = t < best_t
        best_t = np.where(closer, t, best_t)
        best_cos = np.where(closer, cos, best_cos)
        best_refl = np.where(closer, prim.reflectivity, best_refl)
    return best_t, best_cos, best_refl


def cast(dirs: np.ndarray, az0: float, daz: float, origin: np.ndarray, ground: Tuple[np.ndarray, float, float],
         entities: List[List[Primitive]], max_range: float, turn: Optional[int] = None) -> Hits:
    """Cast the (B, A) ray grid (column j at azimuth az0 + j * daz) from `origin`.

    ground: (normal (3,), offset, reflectivity); entities: each a list of primitives; `turn`: columns per
    revolution when the grid is a window of one (see azimuth_columns).
    """
    normal, offset, ground_refl = ground
    t, cos = ground_hit(dirs, origin, normal, offset)
    refl = np.full(t.shape, ground_refl)
    entity = np.where(np.isfinite(t), GROUND_ENTITY, NO_HIT).astype(np.int32)
    potential = np.zeros(len(entities), dtype=np.int64)
    for index, prims in enumerate(entities):
        cols = azimuth_columns(prims, origin, az0, daz, dirs.shape[1], max_range, turn)
        if cols.size == 0:
            continue
        e_t, e_cos, e_refl = _entity_hit(dirs[:, cols], origin, prims)
        potential[index] = int((e_t <= max_range).sum())
        closer = e_t < t[:, cols]
        t[:, cols] = np.where(closer, e_t, t[:, cols])
        cos[:, cols] = np.where(closer, e_cos, cos[:, cols])
        refl[:, cols] = np.where(closer, e_refl, refl[:, cols])
        entity[:, cols] = np.where(closer, index, entity[:, cols])
    return Hits(t=t, cos_incidence=cos, reflectivity=refl, entity=entity, potential=potential)
