"""KITTI calibration (OpenPCDet's `pcdet.utils.calibration_kitti`): LiDAR <-> rectified camera <-> image.

Frames: LiDAR (x forward, y left, z up); rectified camera `rect` (x right, y down, z forward);
image (u, v) pixels of camera 2. Matrices are read as float32 like OpenPCDet; transforms are computed
in float64 and returned in the input's float dtype, so a LiDAR -> rect -> LiDAR round trip is exact
to float rounding.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, Tuple, Union

import numpy as np
from pcdet_trail.utils.errors import DatasetError, MissingFileError

CALIB_SHAPES = {"P2": (3, 4), "P3": (3, 4), "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4)}


def _parse_calib_lines(lines: list, calib_file: Union[str, Path]) -> Dict[str, np.ndarray]:
    """`name: v1 v2 ...` lines -> {name: float32 array}; the name may or may not end in ':'."""
    values = {}
    for line_no, line in enumerate(lines, start=1):
        tokens = line.strip().split()
        if not tokens:
            continue
        name = tokens[0].rstrip(":")
        try:
            values[name] = np.array([float(t) for t in tokens[1:]], dtype=np.float32)
        except ValueError:
            raise DatasetError(f"calib file {calib_file}:{line_no}: non-numeric value in '{name}' line") from None
    return values


def get_calib_from_file(calib_file: Union[str, Path]) -> Dict[str, np.ndarray]:
    """Read a KITTI `calib/<id>.txt` into {'P2', 'P3', 'R0', 'Tr_velo2cam'} (OpenPCDet's keys)."""
    calib_file = Path(calib_file)
    if not calib_file.is_file():
        raise MissingFileError(f"KITTI calib file not found: {calib_file} (expected calib/<id>.txt)")
    with open(calib_file, "r") as f:
        values = _parse_calib_lines(f.readlines(), calib_file)
    for name, shape in CALIB_SHAPES.items():
        if name not in values:
            raise DatasetError(f"calib file {calib_file}: missing '{name}' line "
                               f"(expected KITTI lines P0..P3, R0_rect, Tr_velo_to_cam)")
        if values[name].size != shape[0] * shape[1]:
            raise DatasetError(f"calib file {calib_file}: '{name}' has {values[name].size} values, "
                               f"expected {shape[0] * shape[1]}")
    return {"P2": values["P2"].reshape(3, 4), "P3": values["P3"].reshape(3, 4),
            "R0": values["R0_rect"].reshape(3, 3), "Tr_velo2cam": values["Tr_velo_to_cam"].reshape(3, 4)}


def _float_dtype(array: np.ndarray) -> np.dtype:
    return array.dtype if np.issubdtype(array.dtype, np.floating) else np.dtype(np.float32)


def _affine(pts: np.ndarray, mat: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """(N, 3) @ mat.T + vec in float64, column by column: no BLAS call, which is slow on (N, 3) operands
    when the cores are busy."""
    x, y, z = (pts[:, k].astype(np.float64) for k in range(3))
    return np.stack([x * mat[i, 0] + y * mat[i, 1] + z * mat[i, 2] + vec[i] for i in range(mat.shape[0])], axis=1)


class Calibration:
    """Camera-2 calibration of one KITTI frame; built from a calib file path or a dict of matrices."""

    def __init__(self, calib_file: Union[str, Path, dict]):
        calib = calib_file if isinstance(calib_file, dict) else get_calib_from_file(calib_file)
        self.P2 = np.asarray(calib["P2"], dtype=np.float32).reshape(3, 4)  # 3 x 4
        self.R0 = np.asarray(calib["R0"], dtype=np.float32).reshape(3, 3)  # 3 x 3
        self.V2C = np.asarray(calib["Tr_velo2cam"], dtype=np.float32).reshape(3, 4)  # 3 x 4

        # camera intrinsics and the baseline offset of camera 2 (OpenPCDet's attribute names)
        self.cu, self.cv = self.P2[0, 2], self.P2[1, 2]
        self.fu, self.fv = self.P2[0, 0], self.P2[1, 1]
        self.tx = self.P2[0, 3] / (-self.fu)
        self.ty = self.P2[1, 3] / (-self.fv)

        lidar_to_rect = np.eye(4)
        lidar_to_rect[:3, :] = self.R0.astype(np.float64) @ self.V2C.astype(np.float64)
        self._lidar_to_rect = lidar_to_rect  # (4, 4) float64
        self._rect_to_lidar = np.linalg.inv(lidar_to_rect)
        self._p2 = self.P2.astype(np.float64)
        self._lidar_to_img = self._p2[:, :3] @ lidar_to_rect[:3, :]  # (3, 4)
        self._lidar_to_img[:, 3] += self._p2[:, 3]

    @staticmethod
    def cart_to_hom(pts: np.ndarray) -> np.ndarray:
        """(N, 3 or 2) -> (N, 4 or 3) homogeneous coordinates."""
        return np.hstack((pts, np.ones((pts.shape[0], 1), dtype=pts.dtype)))

    def lidar_to_rect(self, pts_lidar: np.ndarray) -> np.ndarray:
        """(N, 3) LiDAR points -> (N, 3) rectified camera points."""
        pts = np.asarray(pts_lidar)
        out = _affine(pts, self._lidar_to_rect[:3, :3], self._lidar_to_rect[:3, 3])
        return out.astype(_float_dtype(pts))

    def rect_to_lidar(self, pts_rect: np.ndarray) -> np.ndarray:
        """(N, 3) rectified camera points -> (N, 3) LiDAR points."""
        pts = np.asarray(pts_rect)
        out = _affine(pts, self._rect_to_lidar[:3, :3], self._rect_to_lidar[:3, 3])
        return out.astype(_float_dtype(pts))

    def rect_to_img(self, pts_rect: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(N, 3) rect points -> image (N, 2) pixels and (N,) depth in the rect camera frame."""
        pts = np.asarray(pts_rect)
        pts_2d_hom = _affine(pts, self._p2[:, :3], self._p2[:, 3])  # (N, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            pts_img = pts_2d_hom[:, 0:2] / pts[:, 2:3]
        pts_rect_depth = pts_2d_hom[:, 2] - self._p2[2, 3]
        dtype = _float_dtype(pts)
        return pts_img.astype(dtype), pts_rect_depth.astype(dtype)

    def lidar_to_img(self, pts_lidar: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(N, 3) LiDAR points -> image (N, 2) pixels and (N,) rect depth (one composed transform)."""
        pts = np.asarray(pts_lidar)
        pts_2d_hom = _affine(pts, self._lidar_to_img[:, :3], self._lidar_to_img[:, 3])  # (N, 3)
        depth = pts_2d_hom[:, 2] - self._p2[2, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            pts_img = pts_2d_hom[:, 0:2] / depth[:, None]
        dtype = _float_dtype(pts)
        return pts_img.astype(dtype), depth.astype(dtype)

    def img_to_rect(self, u: np.ndarray, v: np.ndarray, depth_rect: np.ndarray) -> np.ndarray:
        """Pixels (N,), (N,) with rect depth (N,) -> (N, 3) rect points."""
        x = ((u - self.cu) * depth_rect) / self.fu + self.tx
        y = ((v - self.cv) * depth_rect) / self.fv + self.ty
        return np.stack((x, y, depth_rect), axis=1)

    def corners3d_to_img_boxes(self, corners3d: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(N, 8, 3) rect corners -> boxes (N, 4) [x1, y1, x2, y2] and corner pixels (N, 8, 2)."""
        corners = np.asarray(corners3d, dtype=np.float64)
        img_pts = _affine(corners.reshape(-1, 3), self._p2[:, :3], self._p2[:, 3]).reshape(-1, 8, 3)
        x, y = img_pts[:, :, 0] / img_pts[:, :, 2], img_pts[:, :, 1] / img_pts[:, :, 2]
        boxes = np.stack((x.min(axis=1), y.min(axis=1), x.max(axis=1), y.max(axis=1)), axis=1)
        boxes_corner = np.stack((x, y), axis=2)
        return boxes, boxes_corner

    def to_info_dict(self) -> Dict[str, np.ndarray]:
        """The 4x4 matrices stored in `kitti_infos_*.pkl` under 'calib' (as OpenPCDet's `kitti_dataset.py`
        `get_infos` writes them), in OpenPCDet's dtypes:
        P2 and Tr_velo_to_cam float64 (padded with a float64 row), R0_rect float32."""
        bottom = np.array([[0.0, 0.0, 0.0, 1.0]])
        p2 = np.concatenate([self.P2, bottom], axis=0)
        r0 = np.zeros((4, 4), dtype=self.R0.dtype)
        r0[:3, :3], r0[3, 3] = self.R0, 1.0
        v2c = np.concatenate([self.V2C, bottom], axis=0)
        return {"P2": p2, "R0_rect": r0, "Tr_velo_to_cam": v2c}
