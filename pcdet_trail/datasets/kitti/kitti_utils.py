"""KITTI file readers and annotation helpers (OpenPCDet's `kitti_utils` plus checked readers)."""
from __future__ import annotations

import struct
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Union

import numpy as np

from pcdet_trail.utils.errors import DatasetError, MissingFileError
from ...utils import box_utils
from ..dataset import check_finite_points

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def read_points_bin(bin_file: Union[str, Path], num_features: int = 4) -> np.ndarray:
    """A velodyne `.bin` as float32 (N, num_features); checks the size and that every value is finite."""
    bin_file = Path(bin_file)
    if not bin_file.is_file():
        raise MissingFileError(f"point cloud file not found: {bin_file}")
    size = bin_file.stat().st_size
    point_bytes = 4 * num_features
    if size % point_bytes != 0:
        raise DatasetError(f"point cloud file {bin_file}: {size} bytes is not a multiple of {point_bytes} "
                           f"(expected float32 x {num_features} features per point)")
    points = np.fromfile(str(bin_file), dtype=np.float32).reshape(-1, num_features)
    return check_finite_points(points, bin_file)


def read_png_shape(png_file: Union[str, Path]) -> np.ndarray:
    """(H, W) int32 of a PNG from its IHDR header (no decoding)."""
    png_file = Path(png_file)
    if not png_file.is_file():
        raise MissingFileError(f"KITTI image not found: {png_file} (expected image_2/<id>.png)")
    with open(png_file, "rb") as f:
        header = f.read(24)
    if len(header) < 24 or header[:8] != PNG_SIGNATURE or header[12:16] != b"IHDR":
        raise DatasetError(f"image file {png_file} is not a PNG (expected a PNG signature and an IHDR chunk)")
    width, height = struct.unpack(">II", header[16:24])
    return np.array([height, width], dtype=np.int32)


def read_road_plane(plane_file: Union[str, Path]) -> Optional[np.ndarray]:
    """The unit ground plane [a, b, c, d] (rect camera frame, normal pointing up) of `planes/<id>.txt`,
    or None if the file does not exist."""
    plane_file = Path(plane_file)
    if not plane_file.exists():
        return None
    with open(plane_file, "r") as f:
        lines = f.readlines()
    try:
        plane = np.asarray([float(v) for v in lines[3].split()])
    except (IndexError, ValueError):
        raise DatasetError(f"plane file {plane_file}: line 4 must hold 4 numbers a b c d") from None
    if plane.size != 4:
        raise DatasetError(f"plane file {plane_file}: line 4 has {plane.size} values, expected 4 (a b c d)")
    if plane[1] > 0:  # camera y points down: make the normal point up
        plane = -plane
    return plane / np.linalg.norm(plane[0:3])


def get_fov_flag(pts_rect: np.ndarray, img_shape: np.ndarray, calib) -> np.ndarray:
    """(N,) mask of rect points in front of the camera that project inside the image (H, W)."""
    pts_img, pts_rect_depth = calib.rect_to_img(pts_rect)
    val_flag_1 = np.logical_and(pts_img[:, 0] >= 0, pts_img[:, 0] < img_shape[1])
    val_flag_2 = np.logical_and(pts_img[:, 1] >= 0, pts_img[:, 1] < img_shape[0])
    return np.logical_and(np.logical_and(val_flag_1, val_flag_2), pts_rect_depth >= 0)


def get_fov_flag_lidar(points: np.ndarray, img_shape: np.ndarray, calib) -> np.ndarray:
    """`get_fov_flag` straight from LiDAR points (N, 3+) with one composed projection."""
    pts_img, depth = calib.lidar_to_img(points[:, 0:3])
    inside_u = (pts_img[:, 0] >= 0) & (pts_img[:, 0] < img_shape[1])
    inside_v = (pts_img[:, 1] >= 0) & (pts_img[:, 1] < img_shape[0])
    return inside_u & inside_v & (depth >= 0)


def info_fov_flag(points: np.ndarray, img_shape: np.ndarray, calib) -> np.ndarray:
    """(N,) camera-FOV mask of LiDAR points (N, 3+) for the info counts, in float32 homogeneous coordinates
    (`lidar_to_rect` then `rect_to_img` of `pcdet/utils/calibration_kitti.py`, as OpenPCDet's `get_infos`), so
    a point on the image border falls on the same side as there."""
    pts = np.ascontiguousarray(points[:, 0:3], dtype=np.float32)
    hom = np.hstack((pts, np.ones((pts.shape[0], 1), dtype=np.float32)))  # (N, 4)
    pts_rect = np.dot(hom, np.dot(calib.V2C.T, calib.R0.T))  # (N, 3) float32
    rect_hom = np.hstack((pts_rect, np.ones((pts_rect.shape[0], 1), dtype=np.float32)))  # (N, 4)
    pts_2d_hom = np.dot(rect_hom, calib.P2.T)  # (N, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        pts_img = (pts_2d_hom[:, 0:2].T / rect_hom[:, 2]).T  # (N, 2)
    depth = pts_2d_hom[:, 2] - calib.P2.T[3, 2]
    inside_u = (pts_img[:, 0] >= 0) & (pts_img[:, 0] < img_shape[1])
    inside_v = (pts_img[:, 1] >= 0) & (pts_img[:, 1] < img_shape[0])
    return inside_u & inside_v & (depth >= 0)


def info_boxes_lidar(location: np.ndarray, dimensions: np.ndarray, rotation_y: np.ndarray, calib) -> np.ndarray:
    """(N, 7) float64 `gt_boxes_lidar` of a KITTI info from label fields (N, 3) float32, (N, 3) l, h, w and (N,).

    The centre is mapped to the LiDAR frame in float32 homogeneous coordinates through the inverse of
    R0 @ Tr_velo_to_cam, the arithmetic of `pcdet/utils/calibration_kitti.py` `rect_to_lidar` that
    `pcdet/datasets/kitti/kitti_dataset.py` `get_infos` uses, so the infos equal OpenPCDet's bit for bit.
    """
    location = np.asarray(location, dtype=np.float32).reshape(-1, 3)
    r0_ext, v2c_ext = np.eye(4, dtype=np.float32), np.eye(4, dtype=np.float32)  # (4, 4) each
    r0_ext[:3, :3] = calib.R0
    v2c_ext[:3, :] = calib.V2C
    hom = np.hstack((location, np.ones((location.shape[0], 1), dtype=np.float32)))  # (N, 4)
    center = np.dot(hom, np.linalg.inv(np.dot(r0_ext, v2c_ext).T))[:, 0:3]  # (N, 3) float32
    dims = np.asarray(dimensions).reshape(-1, 3)
    length, height, width = dims[:, 0:1], dims[:, 1:2], dims[:, 2:3]
    center[:, 2] += height[:, 0] / 2
    heading = -(np.pi / 2 + np.asarray(rotation_y).reshape(-1, 1))
    return np.concatenate([center, length, width, height, heading], axis=1)


def empty_prediction_dict(num_samples: int = 0) -> Dict[str, np.ndarray]:
    """A KITTI det anno with `num_samples` zero rows (also the entry of a frame with no detections)."""
    return {"name": np.zeros(num_samples), "truncated": np.zeros(num_samples), "occluded": np.zeros(num_samples),
            "alpha": np.zeros(num_samples), "bbox": np.zeros([num_samples, 4]),
            "dimensions": np.zeros([num_samples, 3]), "location": np.zeros([num_samples, 3]),
            "rotation_y": np.zeros(num_samples), "score": np.zeros(num_samples),
            "boxes_lidar": np.zeros([num_samples, 7])}


def format_kitti_result_lines(anno: dict) -> List[str]:
    """KITTI submission lines `name -1 -1 alpha x1 y1 x2 y2 h w l x y z ry score` (%.4f)."""
    lines = []
    bbox, loc, dims = anno["bbox"], anno["location"], anno["dimensions"]  # dims are l, h, w
    for idx in range(len(bbox)):
        lines.append("%s -1 -1 %.4f %.4f %.4f %.4f %.4f %.4f %.4f %.4f %.4f %.4f %.4f %.4f %.4f"
                     % (anno["name"][idx], anno["alpha"][idx], bbox[idx][0], bbox[idx][1], bbox[idx][2],
                        bbox[idx][3], dims[idx][1], dims[idx][2], dims[idx][0], loc[idx][0], loc[idx][1],
                        loc[idx][2], anno["rotation_y"][idx], anno["score"][idx]))
    return lines


def transform_annotations_to_kitti_format(annos: List[dict], map_name_to_kitti: Optional[dict] = None,
                                          info_with_fakelidar: bool = False) -> List[dict]:
    """Fill KITTI camera fields of LiDAR annos in place (camera = LiDAR axes permuted, 2D box [0, 0, 50, 50]),
    for evaluating other datasets with the KITTI metric."""
    for anno in annos:
        if "name" not in anno:
            anno["name"] = anno.pop("gt_names")
        if map_name_to_kitti is not None:
            anno["name"] = np.array([map_name_to_kitti[name] for name in anno["name"]])
        num = len(anno["name"])
        anno["bbox"] = np.zeros((num, 4))
        anno["bbox"][:, 2:4] = 50
        anno["truncated"], anno["occluded"] = np.zeros(num), np.zeros(num)
        boxes = (anno["boxes_lidar"] if "boxes_lidar" in anno else anno["gt_boxes_lidar"]).copy()
        if len(boxes) == 0:
            anno["location"] = anno["dimensions"] = np.zeros((0, 3))
            anno["rotation_y"] = anno["alpha"] = np.zeros(0)
            continue
        if info_with_fakelidar:
            boxes = box_utils.boxes3d_kitti_fakelidar_to_lidar(boxes)
        boxes[:, 2] -= boxes[:, 5] / 2
        anno["location"] = np.stack((-boxes[:, 1], -boxes[:, 2], boxes[:, 0]), axis=1)
        anno["dimensions"] = boxes[:, [3, 5, 4]]  # l, w, h -> l, h, w
        anno["rotation_y"] = -boxes[:, 6] - np.pi / 2.0
        anno["alpha"] = -np.arctan2(-boxes[:, 1], boxes[:, 0]) + anno["rotation_y"]
    return annos


def calib_to_matricies(calib) -> Tuple[np.ndarray, np.ndarray]:
    """(V2R (4, 4) LiDAR -> rect camera, P2 (3, 4))."""
    v2c = np.vstack((calib.V2C, np.array([0, 0, 0, 1], dtype=np.float32)))
    r0 = np.eye(4, dtype=np.float32)
    r0[:3, :3] = calib.R0
    return r0 @ v2c, calib.P2
