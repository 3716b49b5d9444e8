"""Street scenes for the simulator: a road along +x with lanes, parking strips and sidewalks; buildings,
walls, poles and trees beside it; cars, pedestrians and cyclists of realistic sizes and poses.

Coordinates: x forward, y left, z up; the road surface is z = z0 + a x + b y (a, b small slopes).
Labelled objects stand on the road with their box bottom at the road height under their centre.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np

from pcdet_trail.utils.errors import UsageError
from .raycast import Primitive

# (l, w, h) ranges in metres, KITTI-like
CLASS_SIZES = {
    "Car": ((3.5, 4.8), (1.55, 1.9), (1.4, 1.75)),
    "Pedestrian": ((0.5, 0.95), (0.45, 0.75), (1.5, 1.9)),
    "Cyclist": ((1.5, 1.9), (0.5, 0.75), (1.6, 1.85)),
}
EGO_HALF_EXTENT = (3.0, 1.5)  # keep-out zone around the sensor vehicle (x, y)


@dataclass
class SceneObject:
    """A labelled object: box (7,) [x, y, z, l, w, h, yaw] (centre), velocity (2,) m/s in the scene frame."""
    name: str
    box: np.ndarray
    velocity: np.ndarray
    reflectivity: float
    obj_id: str


@dataclass
class Road:
    lane_width: float
    num_lanes: int
    parking: float  # width of the parking strip on each side
    sidewalk: float

    @property
    def right_edge(self) -> float:  # y of the right curb (ego lane 0 is centred on y = 0)
        return -self.lane_width / 2 - self.parking

    @property
    def left_edge(self) -> float:
        return self.lane_width * (self.num_lanes - 0.5) + self.parking

    def lane_center(self, k: int) -> float:
        return self.lane_width * k

    def lane_heading(self, k: int) -> float:
        """Right-hand traffic: the lower half of the lanes drive along +x."""
        return 0.0 if k < max(1, self.num_lanes // 2) else np.pi


@dataclass
class Scene:
    ground: Tuple[float, float, float]  # (z0, a, b): road height z = z0 + a x + b y
    ground_reflectivity: float
    road: Road
    objects: List[SceneObject] = field(default_factory=list)
    statics: List[List[Primitive]] = field(default_factory=list)

    def ground_z(self, x: float, y: float) -> float:
        z0, a, b = self.ground
        return z0 + a * x + b * y

    def ground_plane(self) -> Tuple[np.ndarray, float, float]:
        """(unit normal (3,) pointing up, offset, reflectivity) with normal . p + offset = 0."""
        z0, a, b = self.ground
        norm = np.sqrt(a * a + b * b + 1.0)
        return np.array([-a, -b, 1.0]) / norm, -z0 / norm, self.ground_reflectivity


# ---------------------------------------------------------------------------------------- primitives
def _local_box(obj_box: np.ndarray, offset: Tuple[float, float, float], size: Tuple[float, float, float],
               reflectivity: float) -> Primitive:
    """A box at `offset` (box frame, from the bottom centre) with the object's yaw."""
    x, y, z, _, _, h, yaw = obj_box
    cos_y, sin_y = np.cos(yaw), np.sin(yaw)
    center = np.array([x + offset[0] * cos_y - offset[1] * sin_y, y + offset[0] * sin_y + offset[1] * cos_y,
                       z - h / 2 + offset[2]])
    return Primitive("box", center, np.array(size, dtype=np.float64), float(yaw), reflectivity)


def _local_cylinder(obj_box: np.ndarray, offset_xy: Tuple[float, float], z_range: Tuple[float, float],
                    radius: float, reflectivity: float) -> Primitive:
    x, y, z, _, _, h, yaw = obj_box
    cos_y, sin_y = np.cos(yaw), np.sin(yaw)
    center = np.array([x + offset_xy[0] * cos_y - offset_xy[1] * sin_y,
                       y + offset_xy[0] * sin_y + offset_xy[1] * cos_y, 0.0])
    bottom = z - h / 2
    return Primitive("cyl", center, np.array([radius, bottom + z_range[0], bottom + z_range[1]]), 0.0, reflectivity)


def object_primitives(obj: SceneObject) -> List[Primitive]:
    """Primitives of a labelled object, all inside its box."""
    l, w, h = obj.box[3:6]
    refl = obj.reflectivity
    if obj.name == "Car":
        clearance, waist = 0.18, 0.6 * h
        body = _local_box(obj.box, (0.0, 0.0, (clearance + waist) / 2), (l, w, waist - clearance), refl)
        cabin = _local_box(obj.box, (-0.08 * l, 0.0, (waist + h) / 2), (0.5 * l, 0.9 * w, h - waist), 0.08)
        return [body, cabin]
    if obj.name == "Pedestrian":
        radius = 0.5 * min(l, w) * 0.9
        return [_local_cylinder(obj.box, (0.0, 0.0), (0.0, h), radius, refl)]
    bike = _local_box(obj.box, (0.0, 0.0, 0.5), (l, 0.12, 0.95), 0.5)
    rider = _local_cylinder(obj.box, (-0.1 * l, 0.0), (0.75, h), 0.45 * min(w, 0.6), refl)
    return [bike, rider]


# ---------------------------------------------------------------------------------------- layout
class _Occupancy:
    """BEV circles already used, to place things without overlaps."""

    def __init__(self):
        self.circles: List[Tuple[float, float, float]] = []

    def free(self, x: float, y: float, radius: float, margin: float = 0.3) -> bool:
        if abs(x) < EGO_HALF_EXTENT[0] + radius and abs(y) < EGO_HALF_EXTENT[1] + radius:
            return False
        return all((x - cx) ** 2 + (y - cy) ** 2 > (radius + cr + margin) ** 2 for cx, cy, cr in self.circles)

    def add(self, x: float, y: float, radius: float) -> None:
        self.circles.append((x, y, radius))


def random_road(rng: np.random.Generator) -> Road:
    return Road(lane_width=float(rng.uniform(3.2, 3.8)), num_lanes=int(rng.integers(2, 5)),
                parking=float(rng.choice([0.0, 2.4])), sidewalk=float(rng.uniform(2.5, 5.0)))


def _sample_size(rng: np.random.Generator, name: str) -> Tuple[float, float, float]:
    return tuple(float(rng.uniform(*r)) for r in CLASS_SIZES[name])


def _try_add(scene: Scene, occ: _Occupancy, rng: np.random.Generator, name: str, x: float, y: float, yaw: float,
             speed: float = 0.0, size: Optional[tuple] = None) -> bool:
    l, w, h = size or _sample_size(rng, name)
    radius = 0.5 * np.hypot(l, w)
    if not occ.free(x, y, radius):
        return False
    occ.add(x, y, radius)
    refl = float(rng.uniform(0.1, 0.6) if name == "Car" else rng.uniform(0.15, 0.5))
    box = np.array([x, y, scene.ground_z(x, y) + h / 2, l, w, h, yaw], dtype=np.float64)
    velocity = speed * np.array([np.cos(yaw), np.sin(yaw)])
    scene.objects.append(SceneObject(name, box, velocity, refl, "obj_%03d" % len(scene.objects)))
    return True


def add_lane_cars(scene: Scene, occ: _Occupancy, rng: np.random.Generator, x_range: Tuple[float, float],
                  lane_speeds: List[float], car_density: float = 1.0) -> None:
    """Cars queued along each lane with random gaps (3-18 m, divided by `car_density`), heading along the
    lane (some at random yaw)."""
    road = scene.road
    for k in range(road.num_lanes):
        x = x_range[0] + rng.uniform(0.0, 12.0)
        while x < x_range[1]:
            l, w, h = _sample_size(rng, "Car")
            yaw, speed = road.lane_heading(k) + rng.normal(0.0, 0.04), lane_speeds[k]
            if rng.random() < 0.1:  # a car turning or manoeuvring: any yaw, standing
                yaw, speed = rng.uniform(-np.pi, np.pi), 0.0
            y = road.lane_center(k) + rng.uniform(-0.3, 0.3)
            _try_add(scene, occ, rng, "Car", x + l / 2, y, yaw, speed, (l, w, h))
            x += l + rng.uniform(3.0, 18.0) / car_density


def add_parked_cars(scene: Scene, occ: _Occupancy, rng: np.random.Generator, x_range: Tuple[float, float],
                    car_density: float = 1.0) -> None:
    """Cars in the parking strips: a slot is taken with probability 0.7 x `car_density` (at most 1), gaps
    0.8-10 m divided by `car_density`."""
    road = scene.road
    if road.parking <= 0:
        return
    occupied = min(1.0, 0.7 * car_density)
    for side, y_strip in ((-1, road.right_edge + road.parking / 2), (1, road.left_edge - road.parking / 2)):
        x = x_range[0] + rng.uniform(0.0, 8.0)
        while x < x_range[1]:
            l, w, h = _sample_size(rng, "Car")
            if rng.random() < occupied:
                yaw = (0.0 if side < 0 else np.pi) + rng.normal(0.0, 0.05)
                _try_add(scene, occ, rng, "Car", x + l / 2, y_strip + rng.uniform(-0.15, 0.15), yaw, 0.0, (l, w, h))
            x += l + rng.uniform(0.8, 10.0) / car_density


def add_pedestrians(scene: Scene, occ: _Occupancy, rng: np.random.Generator, x_range: Tuple[float, float],
                    count: int) -> None:
    """Pedestrians on both sidewalks, walking at up to 1.5 m/s."""
    road = scene.road
    for _ in range(count):
        side = rng.choice([-1, 1])
        inner = road.right_edge if side < 0 else road.left_edge
        y = inner + side * rng.uniform(0.5, road.sidewalk - 0.4)
        yaw = rng.uniform(-np.pi, np.pi)
        _try_add(scene, occ, rng, "Pedestrian", rng.uniform(*x_range), y, yaw, rng.uniform(0.0, 1.5))


def add_cyclists(scene: Scene, occ: _Occupancy, rng: np.random.Generator, x_range: Tuple[float, float],
                 count: int) -> None:
    """Cyclists near the outer edge of the outer lanes, along the traffic direction."""
    road = scene.road
    for _ in range(count):
        k = 0 if rng.random() < 0.5 else road.num_lanes - 1
        y = road.lane_center(k) + (-1 if k == 0 else 1) * road.lane_width * 0.3
        yaw = road.lane_heading(k) + rng.normal(0.0, 0.05)
        _try_add(scene, occ, rng, "Cyclist", rng.uniform(*x_range), y, yaw, rng.uniform(3.0, 6.0))


def add_statics(scene: Scene, occ: _Occupancy, rng: np.random.Generator, x_range: Tuple[float, float]) -> None:
    """Buildings (with walls in some gaps) behind the sidewalks; poles and trees on them."""
    road = scene.road
    for side in (-1, 1):
        curb = road.right_edge if side < 0 else road.left_edge
        facade = curb + side * (road.sidewalk + rng.uniform(0.0, 4.0))
        x = x_range[0]
        while x < x_range[1]:
            length, depth, gap = rng.uniform(8.0, 30.0), rng.uniform(8.0, 20.0), rng.uniform(0.0, 12.0)
            height = rng.uniform(4.0, 15.0)
            setback = rng.uniform(0.0, 3.0)
            cx, cy = x + length / 2, facade + side * (setback + depth / 2)
            z0 = scene.ground_z(cx, cy) - 0.5
            scene.statics.append([Primitive("box", np.array([cx, cy, z0 + height / 2]),
                                            np.array([length, depth, height]), float(rng.normal(0.0, 0.02)),
                                            float(rng.uniform(0.2, 0.6)))])
            if gap > 3.0 and rng.random() < 0.5:
                wall_h = rng.uniform(1.0, 2.5)
                wx, wy = x + length + gap / 2, facade + side * 0.1
                scene.statics.append([Primitive("box", np.array([wx, wy, scene.ground_z(wx, wy) + wall_h / 2 - 0.2]),
                                                np.array([gap, 0.2, wall_h + 0.4]), 0.0,
                                                float(rng.uniform(0.3, 0.6)))])
            x += length + gap
        x = x_range[0] + rng.uniform(0.0, 10.0)
        while x < x_range[1]:
            y = curb + side * rng.uniform(0.4, 0.8)
            if rng.random() < 0.4:
                radius = rng.uniform(0.08, 0.15)
                if occ.free(x, y, radius):
                    occ.add(x, y, radius)
                    zb = scene.ground_z(x, y) - 0.2
                    scene.statics.append([Primitive("cyl", np.array([x, y, 0.0]),
                                                    np.array([radius, zb, zb + rng.uniform(4.0, 8.0)]), 0.0,
                                                    float(rng.uniform(0.4, 0.8)))])
            else:
                trunk = rng.uniform(0.12, 0.25)
                if occ.free(x, y, trunk):
                    occ.add(x, y, trunk)
                    zb = scene.ground_z(x, y) - 0.2
                    crown_low = zb + rng.uniform(2.4, 3.0)
                    scene.statics.append([
                        Primitive("cyl", np.array([x, y, 0.0]), np.array([trunk, zb, crown_low + 0.2]), 0.0,
                                  float(rng.uniform(0.2, 0.35))),
                        Primitive("cyl", np.array([x, y, 0.0]),
                                  np.array([rng.uniform(1.2, 2.2), crown_low, crown_low + rng.uniform(2.5, 4.0)]),
                                  0.0, float(rng.uniform(0.3, 0.5)))])
            x += rng.uniform(8.0, 20.0)


def street_scene(rng: np.random.Generator, ground_z0: float, slope: float, x_range: Tuple[float, float],
                 lane_speeds: Optional[List[float]] = None, num_pedestrians: Tuple[int, int] = (2, 8),
                 num_cyclists: Tuple[int, int] = (1, 4), object_x_range: Optional[Tuple[float, float]] = None,
                 car_density: float = 1.0) -> Scene:
    """A full street: statics over `x_range`, objects over `object_x_range` (default the same).

    `car_density` > 1 packs the lanes and parking strips with more cars (and always has parking strips);
    1.0 is the default traffic, and gives the same scene for a seed as before the knob existed.
    """
    if car_density <= 0:
        raise UsageError(f"car_density must be > 0, got {car_density}")
    road = random_road(rng)
    if car_density > 1.0:  # denser traffic: the widest road, parking strips on both sides
        road.num_lanes, road.parking = 4, 2.4
    ground = (ground_z0, float(rng.uniform(-slope, slope)), float(rng.uniform(-slope, slope)))
    scene = Scene(ground=ground, ground_reflectivity=float(rng.uniform(0.1, 0.2)), road=road)
    occ = _Occupancy()
    obj_range = object_x_range or x_range
    add_statics(scene, occ, rng, x_range)
    speeds = lane_speeds or [0.0] * road.num_lanes
    add_lane_cars(scene, occ, rng, obj_range, speeds, car_density)
    add_parked_cars(scene, occ, rng, obj_range, car_density)
    add_pedestrians(scene, occ, rng, obj_range, int(rng.integers(*num_pedestrians)))
    add_cyclists(scene, occ, rng, obj_range, int(rng.integers(*num_cyclists)))
    return scene


def entities(scene: Scene) -> List[List[Primitive]]:
    """Primitive lists: one per labelled object (same order as `scene.objects`), then the statics."""
    return [object_primitives(obj) for obj in scene.objects] + list(scene.statics)
