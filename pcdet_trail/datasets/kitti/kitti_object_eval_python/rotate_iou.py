"""Rotated BEV IoU of KITTI camera-frame boxes on the CPU, with the devkit's `criterion` semantics.

OpenPCDet's `rotate_iou_gpu_eval` is a numba.cuda kernel, so its evaluator needs a CUDA GPU. This is the
same function on the CPU: boxes are (N, 5) [x, z, l, w, ry] in the camera frame (x right, z forward,
ry about the downward y axis), whose corners are `centre + R(-ry) @ (+-l/2, +-w/2)` as in the devkit.
The intersection itself comes from the project's single rotated-geometry op,
`iou3d_nms_utils.boxes_bev_intersection`, which uses counter-clockwise LiDAR headings: a camera box
(x, z, l, w, ry) is exactly the LiDAR-style rectangle (x, z, l, w, heading=-ry).
"""
from __future__ import annotations

import numpy as np

from pcdet_trail.ops.iou3d_nms.iou3d_nms_utils import boxes_bev_intersection


def camera_bev_to_rectangles(boxes: np.ndarray) -> np.ndarray:
    """(N, 5) camera [x, z, l, w, ry] -> (N, 7) [x, z, 0, l, w, 1, -ry] for `boxes_bev_intersection`."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    out = np.zeros((boxes.shape[0], 7), dtype=np.float64)
    out[:, [0, 1, 3, 4]] = boxes[:, 0:4]
    out[:, 5] = 1.0
    out[:, 6] = -boxes[:, 4]
    return out


def rotate_iou_cpu_eval(boxes: np.ndarray, query_boxes: np.ndarray, criterion: int = -1) -> np.ndarray:
    """Overlap (N, K) of camera BEV boxes (N, 5) with query_boxes (K, 5), float64 math.

    criterion as the devkit kernel (which evaluates `f(query_box, box)`):
      -1: IoU; 0: intersection / area(query_boxes[k]); 1: intersection / area(boxes[n]);
      any other value: the intersection area itself.
    The result has `boxes`' float dtype, as the reference returns `iou.astype(boxes.dtype)`.
    """
    boxes = np.asarray(boxes)
    query_boxes = np.asarray(query_boxes)
    for name, arr in (("boxes", boxes), ("query_boxes", query_boxes)):
        if arr.ndim != 2 or arr.shape[1] != 5:
            raise ValueError(f"rotate_iou_cpu_eval: {name} must have shape (N, 5) [x, z, l, w, ry], "
                             f"got {arr.shape}")
    out_dtype = boxes.dtype if np.issubdtype(boxes.dtype, np.floating) else np.float64
    if boxes.shape[0] == 0 or query_boxes.shape[0] == 0:
        return np.zeros((boxes.shape[0], query_boxes.shape[0]), dtype=out_dtype)
    inter = boxes_bev_intersection(camera_bev_to_rectangles(boxes), camera_bev_to_rectangles(query_boxes))
    area = boxes[:, 2].astype(np.float64) * boxes[:, 3]  # (N,)
    query_area = query_boxes[:, 2].astype(np.float64) * query_boxes[:, 3]  # (K,)
    with np.errstate(divide="ignore", invalid="ignore"):
        if criterion == -1:
            ratio = inter / (area[:, None] + query_area[None, :] - inter)
        elif criterion == 0:
            ratio = inter / query_area[None, :]
        elif criterion == 1:
            ratio = inter / area[:, None]
        else:
            ratio = inter
    return ratio.astype(out_dtype)


# OpenPCDet's name, kept so `from ...rotate_iou import rotate_iou_gpu_eval` keeps working (runs on the CPU).
def rotate_iou_gpu_eval(boxes: np.ndarray, query_boxes: np.ndarray, criterion: int = -1,
                        device_id: int = 0) -> np.ndarray:
    """OpenPCDet-compatible entry point; `device_id` is accepted for its signature, the work runs on the CPU."""
    return rotate_iou_cpu_eval(boxes, query_boxes, criterion)
