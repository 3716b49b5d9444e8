"""3D IoU and rotated NMS with OpenPCDet's `pcdet.ops.iou3d_nms.iou3d_nms_utils` names and conventions.

Boxes are (N, 7+) [x, y, z, dx, dy, dz, heading, ...] in the LiDAR frame (extra columns are ignored).
Every function runs on the device of its input.

Overlap semantics (keyword `exact`, default False; `use_exact_overlap(True)` changes the default):
* exact=False, the default: OpenPCDet's kernels (`pcdet/ops/iou3d_nms/src/iou3d_cpu.cpp`,
  `iou3d_nms_kernel.cu`), float32, a corner within 1 cm (MARGIN) of the other box counts as inside
  (see `kernel_overlap`). NMS drops a box when its float32 IoU with a kept, higher-scored box is
  `> thresh`. On CPU tensors a numba kernel runs it, elsewhere (or without numba) the torch code of
  `kernel_overlap`; both start from the same float32 box tables.
* exact=True: exact polygon clipping (agrees with shapely), in float64 for numpy / CPU tensors via numba,
  in the input dtype via `rotated_geometry` on other devices.
IoU denominators are OpenPCDet's (BEV: max(union, 1e-8), 3D: max(union, 1e-6)). `boxes_bev_intersection`
(used by the KITTI and Waymo evaluators) is always exact, as the evaluators' own rotate_iou is.
`nms_normal_gpu` is OpenPCDet's axis-aligned IoU in float32 (float64 with exact=True).
"""
from __future__ import annotations

from typing import Optional, Tuple, Union

import numpy as np
import torch

from .. import _numba
from . import _cpu_kernels, kernel_overlap, rotated_geometry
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
    tensor = torch.from_numpy(np.ascontiguousarray(boxes)) if isinstance(boxes, np.ndarray) else boxes
    return tensor if tensor.is_floating_point() else tensor.float()


_exact_default = False


def use_exact_overlap(exact: bool = True) -> None:
    """Set the default of `exact` for every function here (False: OpenPCDet's kernels, True: exact clipping)."""
    global _exact_default
    _exact_default = bool(exact)


def _resolve(exact: Optional[bool]) -> bool:
    return _exact_default if exact is None else bool(exact)


def _kernel_boxes(boxes: ArrayLike) -> np.ndarray:
    """(N, 7) contiguous float64 numpy copy for the exact numba kernels."""
    if isinstance(boxes, torch.Tensor):
        boxes = boxes.detach()[:, :7].cpu().double().numpy()
    return np.ascontiguousarray(boxes[:, :7], dtype=np.float64)


def _cpu_values(boxes_a: ArrayLike, boxes_b: ArrayLike, mode: int, paired: bool, dtype) -> np.ndarray:
    """Exact numba result (N, M) or, when paired, (N,) in numpy dtype `dtype`."""
    a, b = _kernel_boxes(boxes_a), _kernel_boxes(boxes_b)
    if paired:
        out = np.zeros(a.shape[0], dtype=dtype)
        _cpu_kernels.pair_rows(a, b, mode, out)
    else:
        out = np.zeros((a.shape[0], b.shape[0]), dtype=dtype)
        _cpu_kernels.pair_matrix(a, b, mode, out)
    return out


def kernel_overlap_values(a: torch.Tensor, b: torch.Tensor, paired: bool) -> torch.Tensor:
    """OpenPCDet's BEV overlap areas, float32 on a's device: (N, M), or (N,) when paired.

    CPU tensors run the numba kernel when numba is usable, everything else the torch code.
    """
    if not _numba.use_kernels(a.device):
        return kernel_overlap.paired_overlap(a, b) if paired else kernel_overlap.overlap_matrix(a, b)
    a32, b32 = a.detach()[:, :7].float().contiguous(), b.detach()[:, :7].float().contiguous()
    ta, tb = kernel_overlap.box_table(a32).numpy(), kernel_overlap.box_table(b32).numpy()
    if paired:
        out = np.zeros(a32.shape[0], dtype=np.float32)
        _cpu_kernels.kernel_overlap_rows(a32.numpy(), ta, b32.numpy(), tb, out)
    else:
        out = np.zeros((a32.shape[0], b32.shape[0]), dtype=np.float32)
        _cpu_kernels.kernel_overlap_matrix(a32.numpy(), ta, b32.numpy(), tb, out)
    return torch.from_numpy(out)


def _iou_from_overlap(inter: torch.Tensor, a: torch.Tensor, b: torch.Tensor, mode: int,
                      paired: bool) -> torch.Tensor:
    """IoU from BEV overlap areas `inter` (N, M) / (N,), as OpenPCDet's python: BEV in inter's dtype
    (float32 for its kernel), 3D in the boxes' dtype."""
    if mode == INTERSECTION:
        return inter
    if mode == IOU_BEV:
        a, b = a.to(inter.dtype), b.to(inter.dtype)
    if paired:
        top = torch.min(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
        bottom = torch.max(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
        area_a, vol_a = a[:, 3] * a[:, 4], a[:, 3] * a[:, 4] * a[:, 5]
        area_b, vol_b = b[:, 3] * b[:, 4], b[:, 3] * b[:, 4] * b[:, 5]
    else:
        top = torch.min((a[:, 2] + a[:, 5] / 2)[:, None], (b[:, 2] + b[:, 5] / 2)[None])
        bottom = torch.max((a[:, 2] - a[:, 5] / 2)[:, None], (b[:, 2] - b[:, 5] / 2)[None])
        area_a, vol_a = (a[:, 3] * a[:, 4])[:, None], (a[:, 3] * a[:, 4] * a[:, 5])[:, None]
        area_b, vol_b = (b[:, 3] * b[:, 4])[None], (b[:, 3] * b[:, 4] * b[:, 5])[None]
    if mode == IOU_BEV:
        return inter / torch.clamp(area_a + area_b - inter, min=1e-8)
    overlap = inter.to(a.dtype) * torch.clamp(top - bottom, min=0)
    return overlap / torch.clamp(vol_a + vol_b - overlap, min=1e-6)


def pair_values_torch(a: torch.Tensor, b: torch.Tensor, mode: int, paired: bool,
                      exact: bool = False) -> torch.Tensor:
    """The torch path (what non-CPU tensors run; callable on CPU as a reference), either semantics."""
    b = b.to(a.dtype)
    if exact:
        if paired:
            inter = rotated_geometry.paired_intersection_area(a[:, _BEV_COLUMNS], b[:, _BEV_COLUMNS])
        else:
            inter = rotated_geometry.intersection_matrix(a[:, _BEV_COLUMNS], b[:, _BEV_COLUMNS])
    else:
        inter = kernel_overlap.paired_overlap(a, b) if paired else kernel_overlap.overlap_matrix(a, b)
    return _iou_from_overlap(inter, a, b, mode, paired)


def _pair_op(boxes_a: ArrayLike, boxes_b: ArrayLike, mode: int, paired: bool = False,
             exact: bool = False) -> ArrayLike:
    """Dispatch one pair computation: numpy -> numpy, CPU tensor -> numba (or torch), other devices -> torch."""
    _check_boxes(boxes_a, "boxes_a")
    _check_boxes(boxes_b, "boxes_b")
    if paired and boxes_a.shape[0] != boxes_b.shape[0]:
        raise ValueError(f"paired boxes need the same number of rows, got {boxes_a.shape[0]} and {boxes_b.shape[0]}")
    numpy_in = isinstance(boxes_a, np.ndarray) and isinstance(boxes_b, np.ndarray)
    a, b = _as_float_tensor(boxes_a), _as_float_tensor(boxes_b)
    if a.device != b.device:
        raise ValueError(f"boxes_a is on {a.device} but boxes_b is on {b.device}")
    if not exact:
        out = _iou_from_overlap(kernel_overlap_values(a, b, paired), a, b.to(a.dtype), mode, paired).to(a.dtype)
    elif a.device.type != "cpu":
        out = pair_values_torch(a, b, mode, paired, exact=True)
    elif not _numba.use_kernels(a.device):  # float64 math, as the numba kernel's
        out = pair_values_torch(a.double(), b.double(), mode, paired, exact=True).to(a.dtype)
    else:
        dtype = torch.empty(0, dtype=a.dtype).numpy().dtype
        out = torch.from_numpy(_cpu_values(a, b, mode, paired, dtype))
    return out.numpy() if numpy_in else out


def boxes_bev_intersection(boxes_a: ArrayLike, boxes_b: ArrayLike) -> ArrayLike:
    """Exact intersection AREA (N, M) of the rotated BEV rectangles of boxes_a (N, 7+) and boxes_b (M, 7+).

    Always exact clipping (the evaluators' overlap). Uses x, y, dx, dy, heading. numpy in -> numpy out
    (float64 math, result in boxes_a's float dtype); tensor in -> tensor out on the same device.
    """
    return _pair_op(boxes_a, boxes_b, INTERSECTION, exact=True)


def boxes_bev_iou_cpu(boxes_a: ArrayLike, boxes_b: ArrayLike, exact: Optional[bool] = None) -> ArrayLike:
    """Rotated BEV IoU (N, M); numpy in -> numpy float32 out, as OpenPCDet (tensors on any device)."""
    if isinstance(boxes_a, np.ndarray):
        boxes_a = boxes_a.astype(np.float32)
    if isinstance(boxes_b, np.ndarray):
        boxes_b = boxes_b.astype(np.float32)
    return _pair_op(boxes_a, boxes_b, IOU_BEV, exact=_resolve(exact))


def boxes_iou_bev(boxes_a: torch.Tensor, boxes_b: torch.Tensor, exact: Optional[bool] = None) -> torch.Tensor:
    """Rotated BEV IoU (N, M) of boxes_a (N, 7) and boxes_b (M, 7), on their device."""
    return _pair_op(boxes_a, boxes_b, IOU_BEV, exact=_resolve(exact))


def boxes_iou3d_gpu(boxes_a: torch.Tensor, boxes_b: torch.Tensor, exact: Optional[bool] = None) -> torch.Tensor:
    """3D IoU (N, M) = rotated BEV overlap x height overlap / union volume, on the inputs' device."""
    return _pair_op(boxes_a, boxes_b, IOU_3D, exact=_resolve(exact))


def boxes_aligned_iou3d_gpu(boxes_a: torch.Tensor, boxes_b: torch.Tensor,
                            exact: Optional[bool] = None) -> torch.Tensor:
    """3D IoU of row-aligned pairs, shape (N, 1) as in OpenPCDet."""
    return _pair_op(boxes_a, boxes_b, IOU_3D, paired=True, exact=_resolve(exact)).reshape(-1, 1)


def paired_boxes_iou3d_gpu(boxes_a: torch.Tensor, boxes_b: torch.Tensor,
                           exact: Optional[bool] = None) -> torch.Tensor:
    """3D IoU of row-aligned pairs, shape (N,) as in OpenPCDet."""
    return _pair_op(boxes_a, boxes_b, IOU_3D, paired=True, exact=_resolve(exact))


def _score_order(boxes: torch.Tensor, scores: torch.Tensor, pre_maxsize: Optional[int]) -> torch.Tensor:
    """Indices of the boxes by descending score (ties: lower index first), cut to pre_maxsize."""
    _check_boxes(boxes, "boxes")
    if not isinstance(scores, torch.Tensor) or scores.ndim != 1 or scores.shape[0] != boxes.shape[0]:
        shape = tuple(scores.shape) if isinstance(scores, torch.Tensor) else type(scores).__name__
        raise ValueError(f"scores: expected a tensor of shape ({boxes.shape[0]},) to match boxes, got {shape}")
    order = torch.sort(scores, dim=0, descending=True, stable=True).indices
    return order[:pre_maxsize] if pre_maxsize is not None else order


def greedy_scan(over_thresh: np.ndarray, max_keep: int = -1) -> np.ndarray:
    """Keep list (K,) int64 from the (N, N) bool matrix `IoU > thresh` of score-sorted boxes: the host-side
    scan of OpenPCDet's NMS (numba loop, or one numpy row operation per kept box without numba).
    max_keep > 0 stops after that many kept boxes (the same first max_keep as a full scan)."""
    if _numba.AVAILABLE:
        return _cpu_kernels.greedy_scan_suppression(over_thresh, max_keep)
    removed = np.zeros(over_thresh.shape[0], dtype=bool)
    keep = []
    for i in range(over_thresh.shape[0]):
        if not removed[i]:
            keep.append(i)
            if len(keep) == max_keep:
                break
            removed[i + 1:] |= over_thresh[i, i + 1:]
    return np.asarray(keep, dtype=np.int64)


def _threshold_matrix(num: int, thresh: float, iou_rows, exact: bool, device: torch.device) -> np.ndarray:
    """(N, N) bool `IoU > thresh` on the host; iou_rows(start, stop) gives rows start:stop on the device."""
    limit = torch.tensor(thresh, dtype=torch.float64 if exact else torch.float32, device=device)
    rows = [(iou_rows(start, min(start + _NMS_ROW_CHUNK, num)) > limit).cpu()
            for start in range(0, num, _NMS_ROW_CHUNK)]
    return torch.cat(rows).numpy() if rows else np.zeros((0, 0), dtype=bool)


def rotated_nms_keep_device(boxes_sorted: torch.Tensor, thresh: float, exact: bool = False,
                            max_keep: int = -1) -> torch.Tensor:
    """Keep indices (K,) of score-sorted boxes (N, 7+) by rotated BEV NMS, the way the CUDA path does it.

    The `IoU > thresh` matrix is built with torch on the boxes' device (in row blocks, the higher-ranked
    box as box a), then scanned greedily on the host, like OpenPCDet's kernel + host loop. Works on CPU
    tensors too (reference, and the CPU path without numba).
    """
    if not exact:
        over = kernel_overlap.nms_over_thresh(boxes_sorted, thresh, _NMS_ROW_CHUNK).cpu().numpy()
        return torch.from_numpy(greedy_scan(over, max_keep)).to(boxes_sorted.device)
    boxes = boxes_sorted.double()

    def iou_rows(start: int, stop: int) -> torch.Tensor:
        return pair_values_torch(boxes[start:stop], boxes, IOU_BEV, False, exact=True)

    over = _threshold_matrix(boxes.shape[0], thresh, iou_rows, exact, boxes.device)
    return torch.from_numpy(greedy_scan(over, max_keep)).to(boxes_sorted.device)


def _axis_aligned_nms_keep_device(boxes_sorted: torch.Tensor, thresh: float, exact: bool = False,
                                  max_keep: int = -1) -> torch.Tensor:
    """Axis-aligned counterpart of `rotated_nms_keep_device` (OpenPCDet's iou_normal, float32 unless exact)."""
    boxes = boxes_sorted.double() if exact else boxes_sorted.float()
    half = boxes[:, 3:5] / 2
    low, high = boxes[:, 0:2] - half, boxes[:, 0:2] + half  # (N, 2)
    area = boxes[:, 3] * boxes[:, 4]  # (N,)

    def iou_rows(start: int, stop: int) -> torch.Tensor:
        wh = torch.clamp(torch.min(high[start:stop, None], high[None]) - torch.max(low[start:stop, None], low[None]),
                         min=0)  # (R, N, 2)
        inter = wh[..., 0] * wh[..., 1]
        return inter / torch.clamp(area[start:stop, None] + area[None] - inter, min=1e-8)

    over = _threshold_matrix(boxes.shape[0], thresh, iou_rows, exact, boxes.device)
    return torch.from_numpy(greedy_scan(over, max_keep)).to(boxes_sorted.device)


def _rotated_keep_cpu(boxes_sorted: torch.Tensor, thresh: float, exact: bool, max_keep: int) -> torch.Tensor:
    if exact:
        return torch.from_numpy(_cpu_kernels.nms_rotated_sorted(_kernel_boxes(boxes_sorted), float(thresh), max_keep))
    boxes32 = boxes_sorted.detach()[:, :7].float().contiguous()
    table = kernel_overlap.box_table(boxes32).numpy()
    return torch.from_numpy(_cpu_kernels.kernel_nms_sorted(boxes32.numpy(), table, np.float32(thresh), max_keep))


def _axis_aligned_keep_cpu(boxes_sorted: torch.Tensor, thresh: float, exact: bool, max_keep: int) -> torch.Tensor:
    dtype = np.float64 if exact else np.float32
    boxes = np.ascontiguousarray(boxes_sorted.detach()[:, :7].cpu().numpy(), dtype=dtype)
    return torch.from_numpy(_cpu_kernels.nms_axis_aligned_sorted(boxes, dtype(thresh), np.array([0.5, 1e-8], dtype), max_keep))


def _greedy_nms(boxes: torch.Tensor, scores: torch.Tensor, thresh: float, pre_maxsize: Optional[int],
                device_keep, cpu_keep, exact: bool, max_keep: Optional[int] = None) -> torch.Tensor:
    """Sort by score, run the CPU kernel or the device path on the sorted boxes, map back to input rows."""
    order = _score_order(boxes, scores, pre_maxsize)
    if max_keep is not None and max_keep <= 0:
        return order[:0]
    boxes_sorted = boxes[order]
    limit = -1 if max_keep is None else int(max_keep)
    if _numba.use_kernels(boxes.device):
        keep = cpu_keep(boxes_sorted, thresh, exact, limit)
    else:
        keep = device_keep(boxes_sorted, thresh, exact, limit)
    return order[keep].contiguous()


def nms_gpu(boxes: torch.Tensor, scores: torch.Tensor, thresh: float,
            pre_maxsize: Optional[int] = None, exact: Optional[bool] = None, max_keep: Optional[int] = None,
            **kwargs) -> Tuple[torch.Tensor, None]:
    """Rotated BEV NMS: (keep, None), keep (K,) long indices into `boxes` in descending score order.

    A box is suppressed by a kept, higher-scored box when their BEV IoU is > thresh (OpenPCDet's float32
    kernel IoU by default, exact clipping with exact=True). max_keep (not in OpenPCDet) stops the greedy scan
    once that many boxes are kept: the result is the full keep list's first max_keep rows, found without
    testing the rest (OpenPCDet's callers cut the list to NMS_POST_MAXSIZE anyway).
    """
    return _greedy_nms(boxes, scores, thresh, pre_maxsize, rotated_nms_keep_device, _rotated_keep_cpu,
                       _resolve(exact), max_keep), None


def nms_normal_gpu(boxes: torch.Tensor, scores: torch.Tensor, thresh: float,
                   exact: Optional[bool] = None, max_keep: Optional[int] = None,
                   **kwargs) -> Tuple[torch.Tensor, None]:
    """Axis-aligned BEV NMS (heading ignored): (keep, None) with keep in descending score order.

    OpenPCDet's iou_normal in float32 (float64 with exact=True); suppression when IoU > thresh.
    """
    return _greedy_nms(boxes, scores, thresh, None, _axis_aligned_nms_keep_device, _axis_aligned_keep_cpu,
                       _resolve(exact), max_keep), None
