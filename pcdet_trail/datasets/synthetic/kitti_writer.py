"""Simulated frames in the KITTI raw layout, read back by `KittiDataset` exactly like real data.

Writes `training/{velodyne,label_2,calib,image_2,planes}`, `testing/{velodyne,calib,image_2}` and
`ImageSets/{train,val,test}.txt` (even training ids -> train, odd -> val). Labels are camera-frame boxes
of the objects that are in the image and hit by at least one ray; 2D boxes are projected and clipped,
truncation is the fraction of the projected box outside the image, occlusion the fraction of the object's
rays blocked by nearer things (0: < 20 %, 1: < 60 %, 2: more); far or tiny objects become DontCare
(or are left out with `dontcare=False`).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Tuple, Union

import numpy as np

from ...utils import box_utils, common_utils
from ...utils.calibration_kitti import Calibration
from . import png, scene as scene_lib, sensor

IMAGE_SHAPE = (375, 1242)  # H, W
P2 = np.array([[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791],
               [0.0, 0.0, 1.0, 0.002745884]])
P3 = np.array([[721.5377, 0.0, 609.5593, -339.5242], [0.0, 721.5377, 172.854, 2.199936],
               [0.0, 0.0, 1.0, 0.002729905]])
# LiDAR -> camera: an exact axis permutation (so KITTI's heading conversion is exact) and KITTI's offset
TR_VELO_TO_CAM = np.array([[0.0, -1.0, 0.0, -0.004069766], [0.0, 0.0, -1.0, -0.07631618],
                           [1.0, 0.0, 0.0, -0.2717806]])
TR_IMU_TO_VELO = np.array([[1.0, 0.0, 0.0, -0.8086759], [0.0, 1.0, 0.0, 0.3195559], [0.0, 0.0, 1.0, -0.7997231]])
MIN_LABEL_HEIGHT_PX = 20.0  # smaller (or farther than MAX_LABEL_DISTANCE) objects are DontCare
MAX_LABEL_DISTANCE = 70.0
CLASS_COLORS = {"Car": (200, 40, 40), "Pedestrian": (240, 200, 40), "Cyclist": (40, 160, 220)}


def calibration() -> Calibration:
    return Calibration({"P2": P2.astype(np.float32), "R0": np.eye(3, dtype=np.float32),
                        "Tr_velo2cam": TR_VELO_TO_CAM.astype(np.float32)})


def calib_text() -> str:
    rows = [("P0", P2 * np.array([[1, 1, 1, 0]] * 3)), ("P1", P3 * np.array([[1, 1, 1, 0]] * 3)), ("P2", P2),
            ("P3", P3), ("R0_rect", np.eye(3)), ("Tr_velo_to_cam", TR_VELO_TO_CAM), ("Tr_imu_to_velo", TR_IMU_TO_VELO)]
    return "".join("%s: %s\n" % (name, " ".join("%.12e" % v for v in mat.reshape(-1))) for name, mat in rows)


def plane_text(scene: scene_lib.Scene, calib: Calibration) -> str:
    """The road plane in the rect camera frame, normal pointing up (KITTI `planes/<id>.txt`)."""
    normal, offset, _ = scene.ground_plane()
    rot = calib.R0.astype(np.float64) @ calib.V2C[:, :3].astype(np.float64)
    trans = calib.R0.astype(np.float64) @ calib.V2C[:, 3].astype(np.float64)
    normal_cam = rot @ normal
    plane = np.concatenate([normal_cam, [offset - normal_cam @ trans]])
    return "# Plane\nWidth 4\nHeight 1\n%s\n" % " ".join("%.6e" % v for v in plane)


def quantize_to_label_precision(scene: scene_lib.Scene, calib: Calibration) -> None:
    """Round each object's camera box to the label file's 2 decimals and use that box for the geometry,
    so the written labels and the simulated points agree exactly."""
    if not scene.objects:
        return
    boxes = np.stack([obj.box for obj in scene.objects])
    cam = box_utils.boxes3d_lidar_to_kitti_camera(boxes, calib)
    cam[:, 6] = common_utils.limit_period(cam[:, 6], offset=0.5, period=2 * np.pi)
    cam = np.round(cam, 2)
    lidar = box_utils.boxes3d_kitti_camera_to_lidar(cam, calib)
    for obj, box in zip(scene.objects, lidar):
        obj.box = box.astype(np.float64)


@dataclass
class Label:
    name: str
    truncation: float
    occlusion: int
    alpha: float
    bbox: np.ndarray  # (4,)
    box_cam: Optional[np.ndarray]  # (7,) x y z l h w ry, None for DontCare

    def line(self) -> str:
        x1, y1, x2, y2 = self.bbox
        if self.box_cam is None:
            return "DontCare -1 -1 -10 %.2f %.2f %.2f %.2f -1 -1 -1 -1000 -1000 -1000 -10" % (x1, y1, x2, y2)
        x, y, z, l, h, w, ry = self.box_cam
        return ("%s %.2f %d %.2f %.2f %.2f %.2f %.2f %.2f %.2f %.2f %.2f %.2f %.2f %.2f"
                % (self.name, self.truncation, self.occlusion, self.alpha, x1, y1, x2, y2, h, w, l, x, y, z, ry))


def _occlusion_level(visible: int, potential: int) -> int:
    blocked = 1.0 - visible / max(potential, 1)
    return 0 if blocked < 0.2 else (1 if blocked < 0.6 else 2)


def make_labels(scene: scene_lib.Scene, scan: sensor.Scan, calib: Calibration, dontcare: bool = True
                ) -> List[Label]:
    """Labels of the objects visible in the camera, DontCare rows (far / tiny objects) last, or left out."""
    if not scene.objects:
        return []
    boxes = np.stack([obj.box for obj in scene.objects])
    cam = box_utils.boxes3d_lidar_to_kitti_camera(boxes, calib)
    corners = box_utils.boxes3d_to_corners3d_kitti_camera(cam)  # (K, 8, 3)
    raw_2d, _ = calib.corners3d_to_img_boxes(corners)
    clipped = box_utils.boxes3d_kitti_camera_to_imageboxes(cam, calib, image_shape=IMAGE_SHAPE)
    labels, dontcare_rows = [], []
    for k, obj in enumerate(scene.objects):
        if corners[k, :, 2].min() <= 0.1 or scan.visible[k] == 0:
            continue
        area_raw = (raw_2d[k, 2] - raw_2d[k, 0]) * (raw_2d[k, 3] - raw_2d[k, 1])
        area_clip = (clipped[k, 2] - clipped[k, 0]) * (clipped[k, 3] - clipped[k, 1])
        if area_clip <= 1.0:
            continue
        truncation = float(np.clip(1.0 - area_clip / max(area_raw, 1e-6), 0.0, 1.0))
        distance = float(np.linalg.norm(cam[k, [0, 2]]))
        alpha = float(common_utils.limit_period(np.array([cam[k, 6] - np.arctan2(cam[k, 0], cam[k, 2])]),
                                                offset=0.5, period=2 * np.pi)[0])
        tiny = clipped[k, 3] - clipped[k, 1] < MIN_LABEL_HEIGHT_PX or distance > MAX_LABEL_DISTANCE
        label = Label(obj.name, truncation, _occlusion_level(int(scan.visible[k]), int(scan.potential[k])), alpha,
                      clipped[k], None if tiny else cam[k])
        (dontcare_rows if tiny else labels).append(label)
    return labels + (dontcare_rows if dontcare else [])


def render_image(scene: scene_lib.Scene, calib: Calibration) -> np.ndarray:
    """A simple (H, W, 3) rendering: sky, road, then entities' projected boxes painted far to near."""
    height, width = IMAGE_SHAPE
    image = np.empty((height, width, 3), dtype=np.uint8)
    horizon_uv, _ = calib.lidar_to_img(np.array([[1000.0, 0.0, scene.ground_z(1000.0, 0.0)]]))
    horizon = int(np.clip(horizon_uv[0, 1], 0, height))
    sky_rows = np.linspace(0.0, 1.0, max(horizon, 1))[:, None, None]
    image[:horizon] = (np.array([150, 190, 235]) * (1 - 0.3 * sky_rows)).astype(np.uint8)
    image[horizon:] = np.array([90, 90, 95], dtype=np.uint8)
    items = [(obj.box[:3], obj.box, CLASS_COLORS[obj.name]) for obj in scene.objects]
    for prims in scene.statics:
        for prim in prims:
            shade = int(80 + 150 * prim.reflectivity)
            if prim.kind == "box":
                items.append((prim.center, np.concatenate([prim.center, prim.size, [prim.yaw]]), (shade,) * 3))
            else:
                radius, z0, z1 = prim.size
                box = np.array([prim.center[0], prim.center[1], (z0 + z1) / 2, 2 * radius, 2 * radius, z1 - z0, 0.0])
                items.append((box[:3], box, (60, shade, 60) if radius > 0.5 else (110, 90, 70)))
    items.sort(key=lambda item: -float(np.linalg.norm(item[0][:2])))
    for _, box, color in items:
        corners = box_utils.boxes_to_corners_3d(box[None].astype(np.float32))[0]
        uv, depth = calib.lidar_to_img(corners.astype(np.float64))
        if depth.min() <= 0.1:
            continue
        x1, y1 = np.clip(np.floor(uv.min(axis=0)), 0, [width, height]).astype(int)
        x2, y2 = np.clip(np.ceil(uv.max(axis=0)), 0, [width, height]).astype(int)
        if x2 > x1 and y2 > y1:
            image[y1:y2, x1:x2] = color
    return image


def simulate_frame(rng: np.random.Generator, lidar: sensor.LidarModel, car_density: float = 1.0
                   ) -> Tuple[scene_lib.Scene, sensor.Scan]:
    """A KITTI-like street (objects mostly 5-40 m ahead on the road) and its scan."""
    scene = scene_lib.street_scene(rng, ground_z0=-lidar.mount_height, slope=0.008, x_range=(-60.0, 100.0),
                                   object_x_range=(-40.0, 60.0), car_density=car_density)
    scene.objects = [obj for obj in scene.objects if obj.box[0] < 45.0 or rng.random() < 0.3]  # fewer far ones
    calib = calibration()
    quantize_to_label_precision(scene, calib)
    scan = sensor.scan(lidar, np.zeros(3), scene.ground_plane(), scene_lib.entities(scene), rng)
    return scene, scan


def write_frame(root: Path, split_dir: str, frame_id: str, rng: np.random.Generator, lidar: sensor.LidarModel,
                with_labels: bool, dontcare: bool = True, car_density: float = 1.0) -> int:
    """Write one frame's files; returns its number of labelled (non-DontCare) objects."""
    scene, scan = simulate_frame(rng, lidar, car_density)
    calib = calibration()
    base = root / split_dir
    points = np.concatenate([scan.points, np.round(scan.intensity, 2)[:, None]], axis=1).astype(np.float32)
    common_utils.atomic_write_bytes(base / "velodyne" / ("%s.bin" % frame_id), points.tobytes())
    common_utils.atomic_write_bytes(base / "calib" / ("%s.txt" % frame_id), calib_text().encode())
    png.write_png(base / "image_2" / ("%s.png" % frame_id), render_image(scene, calib))
    if not with_labels:
        return 0
    labels = make_labels(scene, scan, calib, dontcare)
    text = "".join(label.line() + "\n" for label in labels)
    common_utils.atomic_write_bytes(base / "label_2" / ("%s.txt" % frame_id), text.encode())
    common_utils.atomic_write_bytes(base / "planes" / ("%s.txt" % frame_id), plane_text(scene, calib).encode())
    return sum(label.box_cam is not None for label in labels)


def write_dataset(out: Union[str, Path], num_frames: int, num_test_frames: int, seed: int,
                  lidar: Optional[sensor.LidarModel] = None, log=print, dontcare: bool = True,
                  car_density: float = 1.0) -> None:
    """`num_frames` labelled training frames (train/val split) and `num_test_frames` unlabelled test frames;
    `car_density` scales the traffic (see `scene.street_scene`)."""
    lidar, out = lidar or sensor.hdl64e(), Path(out)
    train_ids = ["%06d" % i for i in range(num_frames)]
    test_ids = ["%06d" % i for i in range(num_test_frames)]
    num_objects = 0
    for split_code, split_dir, ids in ((0, "training", train_ids), (1, "testing", test_ids)):
        for i, frame_id in enumerate(ids):
            rng = np.random.default_rng([seed, split_code, i])
            num_objects += write_frame(out, split_dir, frame_id, rng, lidar, with_labels=split_code == 0,
                                       dontcare=dontcare, car_density=car_density)
            if (i + 1) % 20 == 0 or i + 1 == len(ids):
                log("kitti %s: %d/%d frames" % (split_dir, i + 1, len(ids)))
    image_sets = {"train": train_ids[0::2], "val": train_ids[1::2], "test": test_ids}
    for name, ids in image_sets.items():
        common_utils.atomic_write_bytes(out / "ImageSets" / ("%s.txt" % name), "".join(i + "\n" for i in ids).encode())
    log("kitti: %d training frames (%d labelled objects), %d test frames in %s"
        % (num_frames, num_objects, num_test_frames, out))
