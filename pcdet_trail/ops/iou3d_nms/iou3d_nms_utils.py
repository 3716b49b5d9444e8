"""3D IoU and rotated NMS with OpenPCDet's `pcdet.ops.iou3d_nms.iou3d_nms_utils` names and conventions.

Boxes are (N, 7+) [x, y, z, dx, dy, dz, heading, ...] in the LiDAR frame (extra columns are ignored).
Every function runs on the device of its input: CPU tensors (and numpy arrays) use exact float64
numba kernels, other devices use the vectorised torch clipping of `rotated_geometry`. The BEV
intersection is exact polygon clipping (no corner margin), so results agree with shapely; IoU
denominators are OpenPCDet's (BEV: max(union, 1e-8), 3D: max(union, 1e-6)).
"""
from __future__ import annotations

from typing import Optional, Tuple, Union

import numpy as np
import torch

from . import _cpu_kernels, rotated_geometry
from ._cpu_kernels import INTERSECTION, IOU_3D, IOU_BEV

ArrayLike = Union[np.ndarray, torch.Tensor]
_BEV_COLUMNS = [0, 1, 3, 4, 6]  # x, y, dx, dy, heading
_NMS_ROW_CHUNK = 1024


def _check_boxes(boxes: ArrayLike, name: str) -> None:
    """Raise a one-line ValueError unless `boxes` is an (N, 7+) array or tensor."""
    if not isinstance(boxes, (np.ndarray, torch.Tensor)):
        raise ValueError(f"{name}: expected a numpy array or torch tensor of shape (N, 7+), got {type(boxes).__name__}")
    if boxes.ndim != 2 or boxes.shape[1] < 7:
        raise ValueError(f"{name}: expected shape (N, 7+) [x, y, z, dx, dy, dz, heading], got {tuple(boxes.shape)}")


def _as_float_tensor(boxes: ArrayLike) -> torch.Tensor:
    tensor = torch.from_numpy(np.asarray(boxes)) if isinstance(boxes, np.ndarray) else boxes
    return tensor if tensor.is_floating_point() else tensor.float()


def _kernel_boxes(boxes: ArrayLike) -> np.ndarray:
    """(N, 7) contiguous float64 numpy copy for the numba kernels."""
    if isinstance(boxes, torch.Tensor):
        boxes = boxes.detach()[:, :7].cpu().double().numpy()
    return np.ascontiguousarray(boxes[:, :7], dtype=np.float64)


def _cpu_values(boxes_a: ArrayLike, boxes_b: ArrayLike, mode: int, paired: bool, dtype) -> np.ndarray:
    """numba result (N, M) or, when paired, (N,) in numpy dtype `dtype`."""
    a, b = _kernel_boxes(boxes_a), _kernel_boxes(boxes_b)
    if paired:
        out = np.zeros(a.shape[0], dtype=dtype)
        _cpu_kernels.pair_rows(a, b, mode, out)
    else:
        out = np.zeros((a.shape[0], b.shape[0]), dtype=dtype)
        _cpu_kernels.pair_matrix(a, b, mode, out)
    return out


def pair_values_torch(a: torch.Tensor, b: torch.Tensor, mode: int, paired: bool) -> torch.Tensor:
    """The torch version of `_cpu_values`: what non-CPU tensors run (callable on CPU as a reference)."""
    b = b.to(a.dtype)
    if paired:
        inter = rotated_geometry.paired_intersection_area(a[:, _BEV_COLUMNS], b[:, _BEV_COLUMNS])
        top = torch.min(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
        bottom = torch.max(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
        area_b, vol_b = b[:, 3] * b[:, 4], b[:, 3] * b[:, 4] * b[:, 5]
        area_a, vol_a = a[:, 3] * a[:, 4], a[:, 3] * a[:, 4] * a[:, 5]
    else:
        inter = rotated_geometry.intersection_matrix(a[:, _BEV_COLUMNS], b[:, _BEV_COLUMNS])
        top = torch.min((a[:, 2] + a[:, 5] / 2)[:, None], (b[:, 2] + b[:, 5] / 2)[None])
        bottom = torch.max((a[:, 2] - a[:, 5] / 2)[:, None], (b[:, 2] - b[:, 5] / 2)[None])
        area_a, vol_a = (a[:, 3] * a[:, 4])[:, None], (a[:, 3] * a[:, 4] * a[:, 5])[:, None]
        area_b, vol_b = (b[:, 3] * b[:, 4])[None], (b[:, 3] * b[:, 4] * b[:, 5])[None]
    if mode == INTERSECTION:
        return inter
    if mode == IOU_BEV:
        return inter / torch.clamp(area_a + area_b - inter, min=1e-8)
    overlap = inter * torch.clamp(top - bottom, min=0)
    return overlap / torch.clamp(vol_a + vol_b - overlap, min=1e-6)


def _pair_op(boxes_a: ArrayLike, boxes_b: ArrayLike, mode: int, paired: bool = False) -> ArrayLike:
    """Dispatch one pair computation: numpy -> numpy, CPU tensor -> numba, other devices -> torch."""
    _check_boxes(boxes_a, "boxes_a")
    _check_boxes(boxes_b, "boxes_b")
    if paired and boxes_a.shape[0] != boxes_b.shape[0]:
        raise ValueError(f"paired boxes need the same number of rows, got {boxes_a.shape[0]} and {boxes_b.shape[0]}")
    if isinstance(boxes_a, np.ndarray) and isinstance(boxes_b, np.ndarray):
        dtype = boxes_a.dtype if np.issubdtype(boxes_a.dtype, np.floating) else np.float64
        return _cpu_values(boxes_a, boxes_b, mode, paired, dtype)
    a, b = _as_float_tensor(boxes_a), _as_float_tensor(boxes_b)
    if a.device != b.device:
        raise ValueError(f"boxes_a is on {a.device} but boxes_b is on {b.device}")
    if a.device.type != "cpu":
        return pair_values_torch(a, b, mode, paired)
    dtype = torch.empty(0, dtype=a.dtype).numpy().dtype
    return torch.from_numpy(_cpu_values(a, b, mode, paired, dtype))


def boxes_bev_intersection(boxes_a: ArrayLike, boxes_b: ArrayLike) -> ArrayLike:
    """Exact intersection AREA (N, M) of the rotated BEV rectangles of boxes_a (N, 7+) and boxes_b (M, 7+).

    Uses x, y, dx, dy, heading. numpy in -> numpy out (float64 math, result in boxes_a's float dtype);
    tensor in -> tensor out on the same device.
    """
    return _pair_op(boxes_a, boxes_b, INTERSECTION)


def boxes_bev_iou_cpu(boxes_a: ArrayLike, boxes_b: ArrayLike) -> ArrayLike:
    """Rotated BEV IoU (N, M); numpy in -> numpy float32 out, as OpenPCDet (tensors on any device)."""
    if isinstance(boxes_a, np.ndarray):
        boxes_a = boxes_a.astype(np.float32)
    if isinstance(boxes_b, np.ndarray):
        boxes_b = boxes_b.astype(np.float32)
    return _pair_op(boxes_a, boxes_b, IOU_BEV)


def boxes_iou_bev(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    """Rotated BEV IoU (N, M) of boxes_a (N, 7) and boxes_b (M, 7), on their device."""
    return _pair_op(boxes_a, boxes_b, IOU_BEV)


def boxes_iou3d_gpu(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    """3D IoU (N, M) = rotated BEV overlap x height overlap / union volume, on the inputs' device."""
    return _pair_op(boxes_a, boxes_b, IOU_3D)


def boxes_aligned_iou3d_gpu(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    """3D IoU of row-aligned pairs, shape (N, 1) as in OpenPCDet."""
    return _pair_op(boxes_a, boxes_b, IOU_3D, paired=True).reshape(-1, 1)


def paired_boxes_iou3d_gpu(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    """3D IoU of row-aligned pairs, shape (N,) as in OpenPCDet."""
    return _pair_op(boxes_a, boxes_b, IOU_3D, paired=True)


def _score_order(boxes: torch.Tensor, scores: torch.Tensor, pre_maxsize: Optional[int]) -> torch.Tensor:
    """Indices of the boxes by descending score (ties: lower index first), cut to pre_maxsize."""
    _check_boxes(boxes, "boxes")
    if not isinstance(scores, torch.Tensor) or scores.ndim != 1 or scores.shape[0] != boxes.shape[0]:
        shape = tuple(scores.shape) if isinstance(scores, torch.Tensor) else type(scores).__name__
        raise ValueError(f"scores: expected a tensor of shape ({boxes.shape[0]},) to match boxes, got {shape}")
    order = torch.sort(scores, dim=0, descending=True, stable=True).indices
    return order[:pre_maxsize] if pre_maxsize is not None else order


def rotated_nms_keep_device(boxes_sorted: torch.Tensor, thresh: float) -> torch.Tensor:
    """Keep indices (K,) of score-sorted boxes (N, 7+) by rotated BEV NMS, the way the CUDA path does it.

    The `IoU > thresh` matrix is built with torch on the boxes' device (in row blocks), then scanned
    greedily on the host, like OpenPCDet's kernel + host loop. Works on CPU tensors too (reference).
    """
    rows = []
    for start in range(0, boxes_sorted.shape[0], _NMS_ROW_CHUNK):
        block = boxes_sorted[start:start + _NMS_ROW_CHUNK]
        rows.append((pair_values_torch(block, boxes_sorted, IOU_BEV, paired=False) > thresh).cpu())
    over = torch.cat(rows).numpy() if rows else np.zeros((0, 0), dtype=bool)
    return torch.from_numpy(_cpu_kernels.greedy_scan_suppression(over)).to(boxes_sorted.device)


def _axis_aligned_nms_keep_device(boxes_sorted: torch.Tensor, thresh: float) -> torch.Tensor:
    """Axis-aligned counterpart of `rotated_nms_keep_device` (the CUDA path of nms_normal_gpu)."""
    half = boxes_sorted[:, 3:5] / 2
    low, high = boxes_sorted[:, 0:2] - half, boxes_sorted[:, 0:2] + half  # (N, 2)
    rows = []
    for start in range(0, boxes_sorted.shape[0], _NMS_ROW_CHUNK):
        stop = start + _NMS_ROW_CHUNK
        wh = torch.clamp(torch.min(high[start:stop, None], high[None]) - torch.max(low[start:stop, None], low[None]),
                         min=0)  # (R, N, 2)
        inter = wh[..., 0] * wh[..., 1]
        area = boxes_sorted[:, 3] * boxes_sorted[:, 4]
        rows.append((inter / torch.clamp(area[start:stop, None] + area[None] - inter, min=1e-8) > thresh).cpu())
    over = torch.cat(rows).numpy() if rows else np.zeros((0, 0), dtype=bool)
    return torch.from_numpy(_cpu_kernels.greedy_scan_suppression(over)).to(boxes_sorted.device)


def _greedy_nms(boxes: torch.Tensor, scores: torch.Tensor, thresh: float, pre_maxsize: Optional[int],
                device_keep, cpu_keep) -> torch.Tensor:
    """Sort by score, run the CPU kernel or the device path on the sorted boxes, map back to input rows."""
    order = _score_order(boxes, scores, pre_maxsize)
    boxes_sorted = boxes[order]
    if boxes.device.type != "cpu":
        keep = device_keep(boxes_sorted, thresh)
    else:
        keep = torch.from_numpy(cpu_keep(_kernel_boxes(boxes_sorted), float(thresh)))
    return order[keep].contiguous()


def nms_gpu(boxes: torch.Tensor, scores: torch.Tensor, thresh: float,
            pre_maxsize: Optional[int] = None, **kwargs) -> Tuple[torch.Tensor, None]:
    """Rotated BEV NMS: (keep, None), keep (K,) long indices into `boxes` in descending score order.

    A box is suppressed by a kept, higher-scored box when their BEV IoU is > thresh.
    """
    return _greedy_nms(boxes, scores, thresh, pre_maxsize, rotated_nms_keep_device,
                       _cpu_kernels.nms_rotated_sorted), None


def nms_normal_gpu(boxes: torch.Tensor, scores: torch.Tensor, thresh: float,
                   **kwargs) -> Tuple[torch.Tensor, None]:
    """Axis-aligned BEV NMS (heading ignored): (keep, None) with keep in descending score order."""
    return _greedy_nms(boxes, scores, thresh, None, _axis_aligned_nms_keep_device,
                       _cpu_kernels.nms_axis_aligned_sorted), None
