"""KITTI label objects (OpenPCDet's `pcdet.utils.object3d_kitti`).

A `label_2/<id>.txt` line has 15 fields (16 with a score):
type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y [score], camera frame, (x, y, z) the
bottom centre of the box.
"""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Union

import numpy as np
from pcdet_trail.utils.errors import DatasetError, MissingFileError

KITTI_CLASSES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc", "DontCare")


def cls_type_to_id(cls_type: str) -> int:
    type_to_id = {"Car": 1, "Pedestrian": 2, "Cyclist": 3, "Van": 4}
    return type_to_id.get(cls_type, -1)


class Object3d:
    """One label line. `level` is the KITTI difficulty (0 easy, 1 moderate, 2 hard, -1 unknown)."""

    def __init__(self, line: str):
        label = line.strip().split()
        if len(label) not in (15, 16):
            raise DatasetError(f"label line has {len(label)} fields, expected 15 (or 16 with a score): "
                               f"'{line.strip()}'")
        if label[0] not in KITTI_CLASSES:
            raise DatasetError(f"unknown KITTI class '{label[0]}', expected one of {', '.join(KITTI_CLASSES)}")
        try:
            values = [float(v) for v in label[1:]]
        except ValueError:
            raise DatasetError(f"label line has a non-numeric field: '{line.strip()}'") from None
        self.src = line
        self.cls_type = label[0]
        self.cls_id = cls_type_to_id(self.cls_type)
        self.truncation = values[0]
        self.occlusion = values[1]  # 0 fully visible, 1 partly occluded, 2 largely occluded, 3 unknown
        self.alpha = values[2]
        self.box2d = np.array(values[3:7], dtype=np.float32)
        self.h, self.w, self.l = values[7], values[8], values[9]
        self.loc = np.array(values[10:13], dtype=np.float32)
        self.dis_to_cam = float(np.linalg.norm(self.loc))
        self.ry = values[13]
        self.score = values[14] if len(values) == 15 else -1.0
        self.level_str: Optional[str] = None
        self.level = self.get_kitti_obj_level()

    def get_kitti_obj_level(self) -> int:
        """KITTI difficulty from the 2D box height (y2 - y1 + 1), truncation and occlusion
        (`pcdet/utils/object3d_kitti.py`)."""
        height = float(self.box2d[3]) - float(self.box2d[1]) + 1
        if height >= 40 and self.truncation <= 0.15 and self.occlusion <= 0:
            self.level_str = "Easy"
            return 0
        if height >= 25 and self.truncation <= 0.3 and self.occlusion <= 1:
            self.level_str = "Moderate"
            return 1
        if height >= 25 and self.truncation <= 0.5 and self.occlusion <= 2:
            self.level_str = "Hard"
            return 2
        self.level_str = "UnKnown"
        return -1

    def generate_corners3d(self) -> np.ndarray:
        """(8, 3) corners in the rect camera frame (bottom face first)."""
        l, h, w = self.l, self.h, self.w
        x_corners = [l / 2, l / 2, -l / 2, -l / 2, l / 2, l / 2, -l / 2, -l / 2]
        y_corners = [0, 0, 0, 0, -h, -h, -h, -h]
        z_corners = [w / 2, -w / 2, -w / 2, w / 2, w / 2, -w / 2, -w / 2, w / 2]
        rot = np.array([[np.cos(self.ry), 0, np.sin(self.ry)],
                        [0, 1, 0],
                        [-np.sin(self.ry), 0, np.cos(self.ry)]])
        corners3d = (rot @ np.vstack([x_corners, y_corners, z_corners])).T  # (8, 3)
        return corners3d + self.loc

    def to_str(self) -> str:
        return ("%s %.3f %.3f %.3f box2d: %s hwl: [%.3f %.3f %.3f] pos: %s ry: %.3f"
                % (self.cls_type, self.truncation, self.occlusion, self.alpha, self.box2d, self.h, self.w, self.l,
                   self.loc, self.ry))

    def to_kitti_format(self) -> str:
        return ("%s %.2f %d %.2f %.2f %.2f %.2f %.2f %.2f %.2f %.2f %.2f %.2f %.2f %.2f"
                % (self.cls_type, self.truncation, int(self.occlusion), self.alpha, self.box2d[0], self.box2d[1],
                   self.box2d[2], self.box2d[3], self.h, self.w, self.l, self.loc[0], self.loc[1], self.loc[2],
                   self.ry))


def get_objects_from_label(label_file: Union[str, Path]) -> List[Object3d]:
    """Parse a `label_2/<id>.txt`; errors name the file and the line."""
    label_file = Path(label_file)
    if not label_file.is_file():
        raise MissingFileError(f"KITTI label file not found: {label_file} (expected label_2/<id>.txt)")
    with open(label_file, "r") as f:
        lines = f.readlines()
    objects = []
    for line_no, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            objects.append(Object3d(line))
        except ValueError as err:
            raise DatasetError(f"label file {label_file}:{line_no}: {err}") from None
    return objects
