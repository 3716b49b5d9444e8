"""3D box helpers with OpenPCDet's names (`pcdet.utils.box_utils`).

LiDAR boxes are (x, y, z, dx, dy, dz, heading) with (x, y, z) the geometric centre; KITTI camera boxes
are (x, y, z, l, h, w, ry) in the rectified camera frame with (x, y, z) the bottom centre.
"""
from __future__ import annotations

import copy
from typing import Optional, Sequence, Union

import numpy as np
import torch

from . import common_utils
from .common_utils import ArrayLike


def boxes_to_corners_3d(boxes3d: ArrayLike) -> ArrayLike:
    """(N, 7) LiDAR boxes -> (N, 8, 3) corners, 0-3 the bottom face and 4-7 the top (`pcdet/utils/box_utils.py`)::

            7 -------- 4
           /|         /|
          6 -------- 5 .
          | |        | |
          . 3 -------- 0
          |/         |/
          2 -------- 1
    """
    boxes, is_numpy = common_utils.check_numpy_to_torch(boxes3d)
    template = boxes.new_tensor((
        [1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1],
        [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1],
    )) / 2
    corners3d = boxes[:, None, 3:6] * template[None, :, :]  # (N, 8, 3)
    corners3d = common_utils.rotate_points_along_z(corners3d, boxes[:, 6]).view(-1, 8, 3)
    corners3d = corners3d + boxes[:, None, 0:3]
    return corners3d.numpy() if is_numpy else corners3d


def in_hull(p: np.ndarray, hull) -> np.ndarray:
    """(N,) bool: points p (N, K) inside the convex hull of `hull` (M, K) corners, or of a prebuilt
    `scipy.spatial.Delaunay`; a point on a face counts as inside (scipy's default tolerance).

    The count OpenPCDet writes into KITTI infos as `num_points_in_gt` (`pcdet/utils/box_utils.py`); a
    degenerate hull (flat box) contains nothing.
    """
    from scipy.spatial import Delaunay, QhullError

    p = np.asarray(p)
    try:
        triangulation = hull if isinstance(hull, Delaunay) else Delaunay(np.asarray(hull))
    except QhullError:
        return np.zeros(p.shape[0], dtype=bool)
    return triangulation.find_simplex(p) >= 0


def mask_boxes_outside_range_numpy(boxes: np.ndarray, limit_range: Sequence[float], min_num_corners: int = 1,
                                   use_center_to_filter: bool = True) -> np.ndarray:
    """(N,) mask of boxes inside [xmin, ymin, zmin, xmax, ymax, zmax]: by centre (3D), or by at least
    `min_num_corners` BEV corners inside the x/y range."""
    limit_range = np.asarray(limit_range)
    boxes = boxes[:, 0:7]
    if use_center_to_filter:
        centers = boxes[:, 0:3]
        return ((centers >= limit_range[0:3]) & (centers <= limit_range[3:6])).all(axis=-1)
    corners = boxes_to_corners_3d(boxes)[:, :, 0:2]  # (N, 8, 2)
    inside = ((corners >= limit_range[0:2]) & (corners <= limit_range[3:5])).all(axis=2)
    return inside.sum(axis=1) >= min_num_corners


def remove_points_in_boxes3d(points: ArrayLike, boxes3d: ArrayLike) -> ArrayLike:
    """Points (N, 3 + C) that lie in none of the boxes (M, 7)."""
    from ..ops.roiaware_pool3d import roiaware_pool3d_utils  # ops import box_utils' floor; keep it lazy

    points_np = points.cpu().numpy() if isinstance(points, torch.Tensor) else np.asarray(points)
    boxes_np = boxes3d.cpu().numpy() if isinstance(boxes3d, torch.Tensor) else np.asarray(boxes3d)
    if boxes_np.shape[0] == 0 or points_np.shape[0] == 0:
        return points
    point_masks = roiaware_pool3d_utils.points_in_boxes_cpu(
        np.ascontiguousarray(points_np[:, 0:3], dtype=np.float32),
        np.ascontiguousarray(boxes_np[:, 0:7], dtype=np.float32))  # (M, N)
    keep = np.asarray(point_masks).sum(axis=0) == 0
    if isinstance(points, torch.Tensor):
        return points[torch.from_numpy(keep).to(points.device)]
    return points[keep]


def boxes3d_kitti_camera_to_lidar(boxes3d_camera: np.ndarray, calib) -> np.ndarray:
    """(N, 7) camera [x, y, z, l, h, w, ry] (bottom centre) -> (N, 7) LiDAR boxes (centre)."""
    boxes = copy.deepcopy(boxes3d_camera)
    xyz_camera, r = boxes[:, 0:3], boxes[:, 6:7]
    l, h, w = boxes[:, 3:4], boxes[:, 4:5], boxes[:, 5:6]
    xyz_lidar = calib.rect_to_lidar(xyz_camera)
    xyz_lidar[:, 2] += h[:, 0] / 2
    return np.concatenate([xyz_lidar, l, w, h, -(r + np.pi / 2)], axis=-1)


def boxes3d_lidar_to_kitti_camera(boxes3d_lidar: np.ndarray, calib) -> np.ndarray:
    """(N, 7) LiDAR boxes (centre) -> (N, 7) camera [x, y, z, l, h, w, ry] (bottom centre)."""
    boxes = copy.deepcopy(boxes3d_lidar)
    xyz_lidar = boxes[:, 0:3]
    l, w, h = boxes[:, 3:4], boxes[:, 4:5], boxes[:, 5:6]
    r = boxes[:, 6:7]
    xyz_lidar[:, 2] -= h.reshape(-1) / 2
    xyz_cam = calib.lidar_to_rect(xyz_lidar)
    return np.concatenate([xyz_cam, l, h, w, -r - np.pi / 2], axis=-1)


def boxes3d_kitti_fakelidar_to_lidar(boxes3d_lidar: np.ndarray) -> np.ndarray:
    """Old-style (x, y, z_bottom, w, l, h, r) LiDAR boxes -> unified LiDAR boxes."""
    boxes = copy.deepcopy(boxes3d_lidar)
    w, l, h, r = boxes[:, 3:4], boxes[:, 4:5], boxes[:, 5:6], boxes[:, 6:7]
    boxes[:, 2] += h[:, 0] / 2
    return np.concatenate([boxes[:, 0:3], l, w, h, -(r + np.pi / 2)], axis=-1)


def boxes3d_kitti_lidar_to_fakelidar(boxes3d_lidar: np.ndarray) -> np.ndarray:
    """Unified LiDAR boxes -> old-style (x, y, z_bottom, w, l, h, r)."""
    boxes = copy.deepcopy(boxes3d_lidar)
    dx, dy, dz, heading = boxes[:, 3:4], boxes[:, 4:5], boxes[:, 5:6], boxes[:, 6:7]
    boxes[:, 2] -= dz[:, 0] / 2
    return np.concatenate([boxes[:, 0:3], dy, dx, dz, -heading - np.pi / 2], axis=-1)


def enlarge_box3d(boxes3d: ArrayLike, extra_width: Union[float, Sequence[float]] = (0, 0, 0)) -> ArrayLike:
    """Boxes with dx, dy, dz grown by `extra_width` (a scalar or 3 values; same type as the input)."""
    boxes, is_numpy = common_utils.check_numpy_to_torch(boxes3d)
    large_boxes3d = boxes.clone()
    large_boxes3d[:, 3:6] += boxes.new_tensor(extra_width).expand(3)[None, :]
    return large_boxes3d.numpy() if is_numpy else large_boxes3d


def boxes3d_to_corners3d_kitti_camera(boxes3d: np.ndarray, bottom_center: bool = True) -> np.ndarray:
    """(N, 7) camera boxes -> (N, 8, 3) corners in the rect frame (same corner order as the LiDAR one)."""
    num = boxes3d.shape[0]
    l, h, w = boxes3d[:, 3], boxes3d[:, 4], boxes3d[:, 5]
    x_corners = np.stack([l / 2, l / 2, -l / 2, -l / 2, l / 2, l / 2, -l / 2, -l / 2], axis=1)  # (N, 8)
    z_corners = np.stack([w / 2, -w / 2, -w / 2, w / 2, w / 2, -w / 2, -w / 2, w / 2], axis=1)
    if bottom_center:
        y_corners = np.zeros((num, 8))
        y_corners[:, 4:8] = -h[:, None]
    else:
        y_corners = np.concatenate([np.repeat(h[:, None] / 2, 4, axis=1), np.repeat(-h[:, None] / 2, 4, axis=1)],
                                   axis=1)
    ry = boxes3d[:, 6]
    cos_r, sin_r = np.cos(ry)[:, None], np.sin(ry)[:, None]
    # rotation about the camera y axis (row-vector form of R = [[c, 0, s], [0, 1, 0], [-s, 0, c]])
    x = x_corners * cos_r + z_corners * sin_r + boxes3d[:, 0:1]
    y = y_corners + boxes3d[:, 1:2]
    z = -x_corners * sin_r + z_corners * cos_r + boxes3d[:, 2:3]
    return np.stack((x, y, z), axis=2).astype(np.float32)


def boxes3d_kitti_camera_to_imageboxes(boxes3d: np.ndarray, calib,
                                       image_shape: Optional[Sequence[int]] = None) -> np.ndarray:
    """(N, 7) camera boxes -> (N, 4) [x1, y1, x2, y2] image boxes of their projected corners, clipped to
    `image_shape` (H, W) when given."""
    corners3d = boxes3d_to_corners3d_kitti_camera(boxes3d)
    pts_img, _ = calib.rect_to_img(corners3d.reshape(-1, 3))
    corners_in_image = pts_img.reshape(-1, 8, 2)
    boxes2d_image = np.concatenate([corners_in_image.min(axis=1), corners_in_image.max(axis=1)], axis=1)
    if image_shape is not None:
        boxes2d_image[:, [0, 2]] = np.clip(boxes2d_image[:, [0, 2]], 0, image_shape[1] - 1)
        boxes2d_image[:, [1, 3]] = np.clip(boxes2d_image[:, [1, 3]], 0, image_shape[0] - 1)
    return boxes2d_image


def boxes_iou_normal(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    """(N, M) IoU of axis-aligned boxes (N, 4), (M, 4) [x1, y1, x2, y2]."""
    if boxes_a.shape[1] != 4 or boxes_b.shape[1] != 4:
        raise ValueError(f"boxes_iou_normal expects (N, 4) and (M, 4) boxes, got {tuple(boxes_a.shape)} "
                         f"and {tuple(boxes_b.shape)}")
    x_min = torch.max(boxes_a[:, 0, None], boxes_b[None, :, 0])
    x_max = torch.min(boxes_a[:, 2, None], boxes_b[None, :, 2])
    y_min = torch.max(boxes_a[:, 1, None], boxes_b[None, :, 1])
    y_max = torch.min(boxes_a[:, 3, None], boxes_b[None, :, 3])
    x_len = torch.clamp_min(x_max - x_min, min=0)
    y_len = torch.clamp_min(y_max - y_min, min=0)
    area_a = (boxes_a[:, 2] - boxes_a[:, 0]) * (boxes_a[:, 3] - boxes_a[:, 1])
    area_b = (boxes_b[:, 2] - boxes_b[:, 0]) * (boxes_b[:, 3] - boxes_b[:, 1])
    a_intersect_b = x_len * y_len
    return a_intersect_b / torch.clamp_min(area_a[:, None] + area_b[None, :] - a_intersect_b, min=1e-6)


def boxes3d_lidar_to_aligned_bev_boxes(boxes3d: torch.Tensor) -> torch.Tensor:
    """(N, 7 + C) LiDAR boxes -> (N, 4) [x1, y1, x2, y2] axis-aligned BEV boxes, dx/dy swapped when the
    heading is nearer to +-90 degrees."""
    rot_angle = common_utils.limit_period(boxes3d[:, 6], offset=0.5, period=np.pi).abs()
    choose_dims = torch.where(rot_angle[:, None] < np.pi / 4, boxes3d[:, [3, 4]], boxes3d[:, [4, 3]])
    return torch.cat((boxes3d[:, 0:2] - choose_dims / 2, boxes3d[:, 0:2] + choose_dims / 2), dim=1)


def boxes3d_nearest_bev_iou(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    """(N, M) IoU of the nearest axis-aligned BEV boxes of (N, 7) and (M, 7) LiDAR boxes."""
    return boxes_iou_normal(boxes3d_lidar_to_aligned_bev_boxes(boxes_a), boxes3d_lidar_to_aligned_bev_boxes(boxes_b))
