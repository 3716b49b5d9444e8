"""KITTI official 3D object evaluation (bbox / BEV / 3D / AOS, R11 and R40) on the CPU.

Same interface and numbers as OpenPCDet's `pcdet/datasets/kitti/kitti_object_eval_python/eval.py`
(the python port of the KITTI devkit): `get_official_eval_result(gt_annos, dt_annos, current_classes)`
returns the printed table and the `<Cls>_3d/moderate_R40`-style dict.

Semantics kept from the devkit (they decide the numbers):
* difficulty filter `clean_data`: a GT of the class is "ignored" (may absorb a detection, is never an FN)
  when occluded > MAX_OCCLUSION, truncated > MAX_TRUNCATION or bbox height (y2 - y1) <= MIN_HEIGHT;
  Van (for Car) and Person_sitting (for Pedestrian) are ignored, other classes and DontCare are skipped;
  a detection is ignored when its bbox height < MIN_HEIGHT (whatever its class), skipped when it has another
  class;
* matching with the strict `overlap > min_overlap`: the threshold pass gives each GT the highest-scoring
  free detection, the PR pass the free detection with the largest overlap (falling back to an ignored one);
* score thresholds from the TP scores (`get_thresholds`, 41 recall sample points), precision made monotone
  from the right, R11 = mean of points 0, 4, ..., 40 and R40 = mean of points 1..40, both x 100;
* detections overlapping a DontCare box (intersection / detection area > min_overlap) are not false
  positives in the bbox metric; AOS similarity (1 + cos(delta alpha)) / 2 on the bbox matches.

Inside, every frame's detections x ground truth overlaps are kept in one flat array (detection-major per
frame) and two numba loops (plain Python when numba is missing, see `pcdet_trail.ops._numba`) run the
devkit's per-frame matching over all frames at once. A frame's
statistics only change when a score threshold adds one of its relevant detections, so the PR pass
recomputes a frame only then. Rotated BEV intersections use `iou3d_nms_utils.boxes_bev_intersection` in
float64 (the reference kernel computes them in float32 on the GPU).
"""
from __future__ import annotations

import io
from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np

from pcdet_trail.ops._numba import njit
from pcdet_trail.ops.iou3d_nms.iou3d_nms_utils import boxes_bev_intersection

from pcdet_trail.utils.errors import ConfigError, DatasetError
from .rotate_iou import camera_bev_to_rectangles

CLASS_NAMES = ["car", "pedestrian", "cyclist", "van", "person_sitting", "truck"]
CLASS_TO_NAME = {0: "Car", 1: "Pedestrian", 2: "Cyclist", 3: "Van", 4: "Person_sitting", 5: "Truck"}
MIN_HEIGHT = [40, 25, 25]
MAX_OCCLUSION = [0, 1, 2]
MAX_TRUNCATION = [0.15, 0.3, 0.5]
N_SAMPLE_PTS = 41
NO_DETECTION = -10000000.0
METRIC_NAMES = {0: "bbox", 1: "bev", 2: "3d"}

GT_KEYS = ("name", "truncated", "occluded", "alpha", "bbox", "dimensions", "location", "rotation_y")
DT_KEYS = ("name", "alpha", "bbox", "dimensions", "location", "rotation_y", "score")
_KEY_WIDTH = {"bbox": 4, "dimensions": 3, "location": 3}


# ----------------------------------------------------------------------------------------------------
# input checks and flattening
# ----------------------------------------------------------------------------------------------------
def _check_annos(annos: Sequence[dict], arg_name: str, keys: Sequence[str]) -> None:
    """One-line ValueError unless every frame dict has `keys` with consistent row counts."""
    for idx, anno in enumerate(annos):
        if not isinstance(anno, dict):
            raise DatasetError(f"{arg_name}[{idx}]: expected a dict of KITTI anno arrays, got {type(anno).__name__}")
        missing = [k for k in keys if k not in anno]
        if missing:
            raise DatasetError(f"{arg_name}[{idx}] is missing key(s) {missing}; expected fields {list(keys)}")
        num = len(anno["name"])
        for key in keys:
            arr = np.asarray(anno[key])
            rows = arr.shape[0] if arr.ndim > 0 else -1
            width = _KEY_WIDTH.get(key)
            if rows != num or (width is not None and num > 0 and (arr.ndim != 2 or arr.shape[1] != width)):
                want = f"({num}, {width})" if width else f"({num},)"
                raise DatasetError(f"{arg_name}[{idx}]['{key}']: expected shape {want} to match 'name', "
                                   f"got {arr.shape}")


def _stack(annos: Sequence[dict], key: str) -> np.ndarray:
    """Concatenate one field over all frames, keeping its dtype; (N, width) for box fields."""
    width = _KEY_WIDTH.get(key)
    parts = [np.asarray(a[key]) for a in annos]
    if width is not None:
        parts = [p.reshape(-1, width) for p in parts]
    if not parts:
        return np.zeros((0, width) if width else (0,))
    return np.concatenate(parts, axis=0)


class FlatAnnos(NamedTuple):
    """The fields of all frames concatenated, one row per labelled object or detection."""
    num: np.ndarray  # (F,) rows of each frame
    name: np.ndarray  # (N,) lower-case class names
    dontcare: np.ndarray  # (N,) bool, name == 'DontCare' (case-sensitive, as the devkit)
    bbox: np.ndarray  # (N, 4) [x1, y1, x2, y2] in the annos' dtype
    alpha: np.ndarray  # (N,) in the dtype of the devkit's data array (bbox, alpha[, score])
    data_dtype: np.dtype  # that dtype
    score: np.ndarray  # (N,) float64 detection scores, zeros for GT
    occluded: np.ndarray  # (N,) GT only, zeros for detections
    truncated: np.ndarray  # (N,) GT only, zeros for detections
    boxes: np.ndarray  # (N, 7) float64 camera boxes [x, y, z, l, h, w, ry], location = bottom centre


def flatten_annos(annos: Sequence[dict], is_gt: bool) -> FlatAnnos:
    """Concatenate per-frame anno dicts: GT (occlusion / truncation used) or detections (score used)."""
    num = np.array([len(a["name"]) for a in annos], dtype=np.int64)
    names = _stack(annos, "name").astype(str)
    bbox, alpha = _stack(annos, "bbox"), _stack(annos, "alpha")
    zeros = np.zeros(int(num.sum()))
    score = zeros if is_gt else _stack(annos, "score")
    data_dtype = np.result_type(bbox, alpha) if is_gt else np.result_type(bbox, alpha, score)
    occluded = _stack(annos, "occluded") if is_gt else zeros
    truncated = _stack(annos, "truncated") if is_gt else zeros
    boxes = np.concatenate([_stack(annos, "location"), _stack(annos, "dimensions"),
                            _stack(annos, "rotation_y").reshape(-1, 1)], axis=1).astype(np.float64)
    return FlatAnnos(num, np.char.lower(names), names == "DontCare", bbox, alpha.astype(data_dtype), data_dtype,
                     score.astype(np.float64), occluded, truncated, boxes)


class FramePairs(NamedTuple):
    """Detection x GT pairs of every frame, detection-major inside a frame."""
    gt_off: np.ndarray  # (F + 1,) start of each frame's GT rows
    dt_off: np.ndarray  # (F + 1,) start of each frame's detection rows
    pair_off: np.ndarray  # (F + 1,) start of each frame's n_dt * n_gt pairs
    dt_index: np.ndarray  # (P,) global detection row of each pair
    gt_index: np.ndarray  # (P,) global GT row of each pair


def _offsets(counts: np.ndarray) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)


def build_frame_pairs(num_gt: np.ndarray, num_dt: np.ndarray) -> FramePairs:
    """All within-frame (detection, GT) pairs for frames with num_gt[f] GT and num_dt[f] detections."""
    num_gt = np.asarray(num_gt, dtype=np.int64)
    num_dt = np.asarray(num_dt, dtype=np.int64)
    gt_off, dt_off = _offsets(num_gt), _offsets(num_dt)
    pair_off = _offsets(num_gt * num_dt)
    frame = np.repeat(np.arange(num_gt.shape[0]), num_gt * num_dt)  # (P,)
    local = np.arange(pair_off[-1]) - pair_off[frame]
    width = np.maximum(num_gt[frame], 1)
    dt_index = dt_off[frame] + local // width
    gt_index = gt_off[frame] + local % width
    return FramePairs(gt_off, dt_off, pair_off, dt_index, gt_index)


# ----------------------------------------------------------------------------------------------------
# overlaps (image IoU, BEV IoU, 3D IoU), computed for within-frame pairs only
# ----------------------------------------------------------------------------------------------------
def image_box_overlap(boxes: np.ndarray, query_boxes: np.ndarray, criterion: int = -1) -> np.ndarray:
    """(N, K) overlap of 2D boxes (N, 4) [x1, y1, x2, y2] with query_boxes (K, 4).

    criterion -1: IoU; 0: intersection / area(boxes[n]); 1: intersection / area(query_boxes[k]);
    other: intersection. Computed in the inputs' dtype and returned in `boxes`' dtype, as the devkit.
    """
    boxes = np.asarray(boxes).reshape(-1, 4)
    query_boxes = np.asarray(query_boxes).reshape(-1, 4)
    return _pair_image_overlap(boxes[:, None, :], query_boxes[None, :, :], criterion).astype(boxes.dtype)


def _pair_image_overlap(b: np.ndarray, q: np.ndarray, criterion: int) -> np.ndarray:
    """Elementwise devkit 2D overlap of broadcastable box arrays b (..., 4) and q (..., 4)."""
    iw = np.minimum(b[..., 2], q[..., 2]) - np.maximum(b[..., 0], q[..., 0])
    ih = np.minimum(b[..., 3], q[..., 3]) - np.maximum(b[..., 1], q[..., 1])
    inter = iw * ih
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    area_q = (q[..., 2] - q[..., 0]) * (q[..., 3] - q[..., 1])
    if criterion == -1:
        union = area_b + area_q - inter
    elif criterion == 0:
        union = area_b
    elif criterion == 1:
        union = area_q
    else:
        union = np.ones_like(inter)
    keep = (iw > 0) & (ih > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(keep, inter / np.where(keep, union, 1), 0)


def _bev_intersections(gt_boxes: np.ndarray, dt_boxes: np.ndarray, pairs: FramePairs) -> np.ndarray:
    """(P,) rotated BEV intersection area of every pair, from camera boxes (N, 7) [x, y, z, l, h, w, ry]."""
    gt_rect = camera_bev_to_rectangles(gt_boxes[:, [0, 2, 3, 5, 6]])
    dt_rect = camera_bev_to_rectangles(dt_boxes[:, [0, 2, 3, 5, 6]])
    out = np.zeros(pairs.pair_off[-1], dtype=np.float64)
    for f in np.flatnonzero(np.diff(pairs.pair_off)):
        g0, g1 = pairs.gt_off[f], pairs.gt_off[f + 1]
        d0, d1 = pairs.dt_off[f], pairs.dt_off[f + 1]
        out[pairs.pair_off[f]:pairs.pair_off[f + 1]] = boxes_bev_intersection(dt_rect[d0:d1], gt_rect[g0:g1]).ravel()
    return out


def pair_overlaps(gt: FlatAnnos, dt: FlatAnnos, pairs: FramePairs, metric: int) -> np.ndarray:
    """(P,) float64 overlap of every within-frame (detection, GT) pair for metric 0 bbox, 1 bev, 2 3d."""
    if metric == 0:
        iou = _pair_image_overlap(dt.bbox[pairs.dt_index], gt.bbox[pairs.gt_index], -1)
        return iou.astype(dt.bbox.dtype).astype(np.float64)
    if metric not in (1, 2):
        raise ValueError(f"metric must be 0 (bbox), 1 (bev) or 2 (3d), got {metric}")
    inter = _bev_intersections(gt.boxes, dt.boxes, pairs)
    g, d = gt.boxes[pairs.gt_index], dt.boxes[pairs.dt_index]  # (P, 7) each
    with np.errstate(divide="ignore", invalid="ignore"):
        if metric == 1:
            iou = inter / (d[:, 3] * d[:, 5] + g[:, 3] * g[:, 5] - inter)
        else:
            # camera y points down and locations are bottom centres: a box spans [y - h, y]
            height = np.minimum(d[:, 1], g[:, 1]) - np.maximum(d[:, 1] - d[:, 4], g[:, 1] - g[:, 4])
            inter3d = height * inter
            iou = inter3d / (np.prod(d[:, 3:6], axis=1) + np.prod(g[:, 3:6], axis=1) - inter3d)
            iou = np.where((inter > 0) & (height > 0), iou, 0.0)
    return np.nan_to_num(iou, nan=0.0, posinf=0.0, neginf=0.0)


def dontcare_overlaps(gt: FlatAnnos, dt: FlatAnnos) -> Tuple[np.ndarray, np.ndarray]:
    """Per frame detection x DontCare overlaps (intersection / detection area): (flat (Q,), offsets (F + 1,)).

    As the devkit, detections enter in the dtype of their [bbox, alpha, score] data, DontCare boxes in float64.
    """
    frame_of_gt = np.repeat(np.arange(len(gt.num)), gt.num)
    num_dc = np.bincount(frame_of_gt[gt.dontcare], minlength=len(gt.num))
    pairs = build_frame_pairs(num_dc, dt.num)
    dt_bbox = dt.bbox.astype(dt.data_dtype)
    dc_bbox = gt.bbox[gt.dontcare].astype(np.float64)
    ratio = _pair_image_overlap(dt_bbox[pairs.dt_index], dc_bbox[pairs.gt_index], 0)
    return ratio.astype(dt.data_dtype).astype(np.float64), pairs.pair_off


# ----------------------------------------------------------------------------------------------------
# difficulty filter
# ----------------------------------------------------------------------------------------------------
class CleanData(NamedTuple):
    """Result of the devkit's `clean_data` for one class and difficulty, over all frames."""
    num_valid_gt: int
    ignored_gt: np.ndarray  # (G,) int64: 0 counted, 1 ignored (may match, never FN), -1 not this class
    ignored_dt: np.ndarray  # (D,) int64: 0 counted, 1 ignored (too small), -1 not this class


def clean_frames(gt: FlatAnnos, dt: FlatAnnos, current_class: int, difficulty: int) -> CleanData:
    """The devkit's per-frame `clean_data` GT / detection filter, vectorised over all frames at once."""
    cls_name = CLASS_NAMES[current_class]
    height = gt.bbox[:, 3] - gt.bbox[:, 1]
    neighbour = {"car": "van", "pedestrian": "person_sitting"}.get(cls_name)
    valid_class = np.where(gt.name == cls_name, 1, np.where(gt.name == neighbour, 0, -1))
    ignore = ((gt.occluded > MAX_OCCLUSION[difficulty]) | (gt.truncated > MAX_TRUNCATION[difficulty])
              | (height <= MIN_HEIGHT[difficulty]))
    ignored_gt = np.where((valid_class == 1) & ~ignore, 0,
                          np.where((valid_class == 0) | ((valid_class == 1) & ignore), 1, -1))
    dt_height = np.abs(dt.bbox[:, 3] - dt.bbox[:, 1])
    ignored_dt = np.where(dt_height < MIN_HEIGHT[difficulty], 1, np.where(dt.name == cls_name, 0, -1))
    return CleanData(int((ignored_gt == 0).sum()), ignored_gt.astype(np.int64), ignored_dt.astype(np.int64))


# ----------------------------------------------------------------------------------------------------
# numba kernels: the devkit's per-frame matching, run over all frames
# ----------------------------------------------------------------------------------------------------
@njit(cache=True)
def _frame_statistics(overlaps, ignored_gt, ignored_det, dt_scores, gt_alphas, dt_alphas, dc_overlaps,
                      metric, min_overlap, thresh, compute_fp, compute_aos, tp_scores):
    """One frame of the devkit's `compute_statistics_jit`; returns (tp, fp, fn, similarity, num_tp_scores).

    overlaps: (n_dt * n_gt,) detection-major; dc_overlaps: (n_dt * n_dc,) detection-major.
    The score of every TP is written to tp_scores (the threshold pass reads them).
    """
    n_gt, n_dt = ignored_gt.shape[0], ignored_det.shape[0]
    n_dc = dc_overlaps.shape[0] // n_dt if n_dt > 0 else 0
    assigned = np.zeros(n_dt, dtype=np.bool_)
    below = np.zeros(n_dt, dtype=np.bool_)
    if compute_fp:
        for j in range(n_dt):
            below[j] = dt_scores[j] < thresh
    tp, fp, fn, num_scores = 0, 0, 0, 0
    similarity = 0.0
    for i in range(n_gt):
        if ignored_gt[i] == -1:
            continue
        det_idx = -1
        valid_detection = NO_DETECTION
        max_overlap = 0.0
        assigned_ignored_det = False
        for j in range(n_dt):
            if ignored_det[j] == -1 or assigned[j] or below[j]:
                continue
            overlap = overlaps[j * n_gt + i]
            if not compute_fp and overlap > min_overlap and dt_scores[j] > valid_detection:
                det_idx = j
                valid_detection = dt_scores[j]
            elif (compute_fp and overlap > min_overlap and (overlap > max_overlap or assigned_ignored_det)
                  and ignored_det[j] == 0):
                max_overlap = overlap
                det_idx = j
                valid_detection = 1.0
                assigned_ignored_det = False
            elif compute_fp and overlap > min_overlap and valid_detection == NO_DETECTION and ignored_det[j] == 1:
                det_idx = j
                valid_detection = 1.0
                assigned_ignored_det = True
        if valid_detection == NO_DETECTION:
            if ignored_gt[i] == 0:
                fn += 1
        elif ignored_gt[i] == 1 or ignored_det[det_idx] == 1:
            assigned[det_idx] = True
        else:
            tp += 1
            tp_scores[num_scores] = dt_scores[det_idx]
            num_scores += 1
            if compute_aos:
                delta = np.float64(gt_alphas[i] - dt_alphas[det_idx])  # subtract in the data dtype, as the devkit
                similarity += (1.0 + np.cos(delta)) / 2.0
            assigned[det_idx] = True
    if compute_fp:
        for j in range(n_dt):
            if not (assigned[j] or ignored_det[j] != 0 or below[j]):
                fp += 1
        if metric == 0:
            for k in range(n_dc):
                for j in range(n_dt):
                    if assigned[j] or ignored_det[j] != 0 or below[j]:
                        continue
                    if dc_overlaps[j * n_dc + k] > min_overlap:
                        assigned[j] = True
                        fp -= 1
        if compute_aos and tp == 0 and fp == 0:
            similarity = -1.0
    return tp, fp, fn, similarity, num_scores


@njit(cache=True)
def _collect_tp_scores(overlaps, pair_off, gt_off, dt_off, ignored_gt, ignored_det, dt_scores, min_overlap):
    """Threshold pass: the scores of all TPs (highest-score matching, no threshold), all frames."""
    out = np.empty(ignored_gt.shape[0], dtype=np.float64)
    no_dc = np.zeros(0, dtype=np.float64)
    count = 0
    for f in range(gt_off.shape[0] - 1):
        g0, g1, d0, d1 = gt_off[f], gt_off[f + 1], dt_off[f], dt_off[f + 1]
        # alphas and DontCare boxes are not used by this pass: empty arrays stand in for them
        _, _, _, _, num = _frame_statistics(
            overlaps[pair_off[f]:pair_off[f + 1]], ignored_gt[g0:g1], ignored_det[d0:d1], dt_scores[d0:d1],
            dt_scores[d0:d0], dt_scores[d0:d0], no_dc, 0, min_overlap, 0.0, False, False, out[count:])
        count += num
    return out[:count]


@njit(cache=True)
def _accumulate_pr(overlaps, pair_off, dc_overlaps, dc_off, gt_off, dt_off, ignored_gt, ignored_det, dt_scores,
                   gt_alphas, dt_alphas, metric, min_overlap, thresholds, compute_aos):
    """PR pass: (T, 4) sums of [tp, fp, fn, similarity] over frames at each score threshold."""
    num_t = thresholds.shape[0]
    pr = np.zeros((num_t, 4), dtype=np.float64)
    scratch = np.empty(ignored_gt.shape[0] + 1, dtype=np.float64)
    for f in range(gt_off.shape[0] - 1):
        g0, g1, d0, d1 = gt_off[f], gt_off[f + 1], dt_off[f], dt_off[f + 1]
        igt, idt, scores = ignored_gt[g0:g1], ignored_det[d0:d1], dt_scores[d0:d1]
        prev_active = -1
        tp, fp, fn, similarity = 0, 0, 0, 0.0
        for t in range(num_t):
            active = 0  # relevant detections kept by this threshold; the frame's result depends only on them
            for j in range(d1 - d0):
                if idt[j] != -1 and not (scores[j] < thresholds[t]):
                    active += 1
            if active != prev_active:
                tp, fp, fn, similarity, _ = _frame_statistics(
                    overlaps[pair_off[f]:pair_off[f + 1]], igt, idt, scores, gt_alphas[g0:g1], dt_alphas[d0:d1],
                    dc_overlaps[dc_off[f]:dc_off[f + 1]], metric, min_overlap, thresholds[t], True, compute_aos,
                    scratch)
                prev_active = active
            pr[t, 0] += tp
            pr[t, 1] += fp
            pr[t, 2] += fn
            if similarity != -1.0:
                pr[t, 3] += similarity
    return pr


@njit(cache=True)
def _thresholds_from_sorted(scores_desc, num_gt, num_sample_pts):
    current_recall = 0.0
    out = np.empty(scores_desc.shape[0], dtype=np.float64)
    count = 0
    n = scores_desc.shape[0]
    for i in range(n):
        l_recall = (i + 1) / num_gt
        r_recall = (i + 2) / num_gt if i < n - 1 else l_recall
        if (r_recall - current_recall) < (current_recall - l_recall) and i < n - 1:
            continue
        out[count] = scores_desc[i]
        count += 1
        current_recall += 1 / (num_sample_pts - 1.0)
    return out[:count]


def get_thresholds(scores: np.ndarray, num_gt: int, num_sample_pts: int = N_SAMPLE_PTS) -> np.ndarray:
    """Score thresholds at the devkit's recall sample points, from the TP scores (descending)."""
    scores = np.sort(np.asarray(scores, dtype=np.float64))[::-1].copy()
    if num_gt <= 0 or scores.shape[0] == 0:
        return np.zeros(0, dtype=np.float64)
    return _thresholds_from_sorted(scores, int(num_gt), int(num_sample_pts))


# ----------------------------------------------------------------------------------------------------
# per-metric evaluation and AP
# ----------------------------------------------------------------------------------------------------
def eval_class(gt_annos: Sequence[dict], dt_annos: Sequence[dict], current_classes: Sequence[int],
               difficultys: Sequence[int], metric: int, min_overlaps: np.ndarray,
               compute_aos: bool = False) -> Dict[str, np.ndarray]:
    """Recall / precision / orientation curves, each (num_class, num_difficulty, num_minoverlap, 41).

    min_overlaps: (num_minoverlap, 3 metrics, num_class); metric 0 bbox, 1 bev, 2 3d.
    """
    if len(gt_annos) != len(dt_annos):
        raise DatasetError(f"gt_annos and dt_annos need one dict per frame each, "
                           f"got {len(gt_annos)} and {len(dt_annos)}")
    gt, dt = flatten_annos(gt_annos, is_gt=True), flatten_annos(dt_annos, is_gt=False)
    return _eval_flat(gt, dt, current_classes, difficultys, metric, min_overlaps, compute_aos)


def _eval_flat(gt: FlatAnnos, dt: FlatAnnos, current_classes: Sequence[int], difficultys: Sequence[int],
               metric: int, min_overlaps: np.ndarray, compute_aos: bool) -> Dict[str, np.ndarray]:
    """`eval_class` on flattened annos."""
    pairs = build_frame_pairs(gt.num, dt.num)
    overlaps = pair_overlaps(gt, dt, pairs, metric)
    if metric == 0:
        dc_over, dc_off = dontcare_overlaps(gt, dt)
    else:  # DontCare regions only matter for the 2D metric
        dc_over, dc_off = np.zeros(0), np.zeros_like(pairs.dt_off)
    shape = (len(current_classes), len(difficultys), len(min_overlaps), N_SAMPLE_PTS)
    curves = {"recall": np.zeros(shape), "precision": np.zeros(shape), "orientation": np.zeros(shape)}
    for m, current_class in enumerate(current_classes):
        for l, difficulty in enumerate(difficultys):
            clean = clean_frames(gt, dt, current_class, difficulty)
            for k, min_overlap in enumerate(min_overlaps[:, metric, m]):
                tp_scores = _collect_tp_scores(overlaps, pairs.pair_off, pairs.gt_off, pairs.dt_off, clean.ignored_gt,
                                               clean.ignored_dt, dt.score, float(min_overlap))
                thresholds = get_thresholds(tp_scores, clean.num_valid_gt)
                pr = _accumulate_pr(overlaps, pairs.pair_off, dc_over, dc_off, pairs.gt_off, pairs.dt_off,
                                    clean.ignored_gt, clean.ignored_dt, dt.score, gt.alpha, dt.alpha, metric,
                                    float(min_overlap), thresholds, compute_aos)
                _fill_curves(curves, (m, l, k), pr, compute_aos)
    return curves


def _fill_curves(curves: Dict[str, np.ndarray], index: Tuple[int, int, int], pr: np.ndarray, compute_aos: bool) -> None:
    """Recall, precision (and AOS) at each threshold, then made non-increasing (max over the right)."""
    num_t = pr.shape[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        values = {"recall": pr[:, 0] / (pr[:, 0] + pr[:, 2]), "precision": pr[:, 0] / (pr[:, 0] + pr[:, 1])}
        if compute_aos:
            values["orientation"] = pr[:, 3] / (pr[:, 0] + pr[:, 1])
    for name, value in values.items():
        curve = curves[name][index]
        curve[:num_t] = value
        curve[:num_t] = np.maximum.accumulate(curve[::-1])[::-1][:num_t]


def _sum_points(prec: np.ndarray, indices: range) -> np.ndarray:
    """Sum of curve points added one index at a time (the devkit's order, so results match bit for bit)."""
    total = np.zeros(prec.shape[:-1])
    for i in indices:
        total = total + prec[..., i]
    return total


def get_mAP(prec: np.ndarray) -> np.ndarray:
    """R11 AP x 100: mean of the 41-point curve at indices 0, 4, ..., 40."""
    return _sum_points(prec, range(0, prec.shape[-1], 4)) / 11 * 100


def get_mAP_R40(prec: np.ndarray) -> np.ndarray:
    """R40 AP x 100: mean of the 41-point curve at indices 1..40."""
    return _sum_points(prec, range(1, prec.shape[-1])) / 40 * 100


def do_eval(gt_annos: Sequence[dict], dt_annos: Sequence[dict], current_classes: Sequence[int],
            min_overlaps: np.ndarray, compute_aos: bool = False, PR_detail_dict: Optional[dict] = None):
    """bbox, bev, 3d (and aos) APs, each (num_class, 3 difficulties, num_minoverlap).

    Returns (mAP_bbox, mAP_bev, mAP_3d, mAP_aos, mAP_bbox_R40, mAP_bev_R40, mAP_3d_R40, mAP_aos_R40);
    the aos entries are None unless compute_aos. PR_detail_dict, if given, receives the precision curves.
    """
    if len(gt_annos) != len(dt_annos):
        raise DatasetError(f"gt_annos and dt_annos need one dict per frame each, "
                           f"got {len(gt_annos)} and {len(dt_annos)}")
    gt, dt = flatten_annos(gt_annos, is_gt=True), flatten_annos(dt_annos, is_gt=False)
    difficultys = [0, 1, 2]
    results = {}
    for metric, name in METRIC_NAMES.items():
        with_aos = compute_aos and metric == 0
        ret = _eval_flat(gt, dt, current_classes, difficultys, metric, min_overlaps, with_aos)
        results[name] = (get_mAP(ret["precision"]), get_mAP_R40(ret["precision"]))
        if PR_detail_dict is not None:
            PR_detail_dict[name] = ret["precision"]
        if with_aos:
            results["aos"] = (get_mAP(ret["orientation"]), get_mAP_R40(ret["orientation"]))
            if PR_detail_dict is not None:
                PR_detail_dict["aos"] = ret["orientation"]
    aos, aos_r40 = results.get("aos", (None, None))
    return (results["bbox"][0], results["bev"][0], results["3d"][0], aos,
            results["bbox"][1], results["bev"][1], results["3d"][1], aos_r40)


# ----------------------------------------------------------------------------------------------------
# official entry point
# ----------------------------------------------------------------------------------------------------
def official_min_overlaps() -> np.ndarray:
    """(2 sets, 3 metrics [bbox, bev, 3d], 6 classes) IoU thresholds: set 0 strict, set 1 loose."""
    strict = np.array([[0.7, 0.5, 0.5, 0.7, 0.5, 0.7]] * 3)
    loose = np.array([[0.7, 0.5, 0.5, 0.7, 0.5, 0.5],
                      [0.5, 0.25, 0.25, 0.5, 0.25, 0.5],
                      [0.5, 0.25, 0.25, 0.5, 0.25, 0.5]])
    return np.stack([strict, loose], axis=0)


def _class_indices(current_classes: Union[str, int, Sequence[Union[str, int]]]) -> List[int]:
    if not isinstance(current_classes, (list, tuple)):
        current_classes = [current_classes]
    name_to_class = {v: k for k, v in CLASS_TO_NAME.items()}
    indices = []
    for cls in current_classes:
        idx = name_to_class.get(cls) if isinstance(cls, str) else cls
        if idx not in CLASS_TO_NAME:
            raise ConfigError(f"current_classes: unknown KITTI class {cls!r}; expected one of "
                              f"{list(CLASS_TO_NAME.values())} or their indices 0..5")
        indices.append(int(idx))
    return indices


def _aos_available(dt_annos: Sequence[dict]) -> bool:
    """AOS is computed when the first frame with detections has a real alpha (not -10)."""
    for anno in dt_annos:
        alpha = np.asarray(anno["alpha"])
        if alpha.shape[0] != 0:
            return bool(alpha[0] != -10)
    return False


def _line(value: str) -> str:
    out = io.StringIO()
    print(value, file=out)
    return out.getvalue()


def _format_block(title: str, bbox, bev, d3, aos) -> str:
    text = _line(title)
    for label, values in (("bbox AP", bbox), ("bev  AP", bev), ("3d   AP", d3)):
        text += _line(f"{label}:{values[0]:.4f}, {values[1]:.4f}, {values[2]:.4f}")
    if aos is not None:
        text += _line(f"aos  AP:{aos[0]:.2f}, {aos[1]:.2f}, {aos[2]:.2f}")
    return text


def get_official_eval_result(gt_annos: Sequence[dict], dt_annos: Sequence[dict],
                             current_classes: Union[str, int, Sequence[Union[str, int]]],
                             PR_detail_dict: Optional[dict] = None) -> Tuple[str, Dict[str, float]]:
    """KITTI AP table (R11 and R40, strict and loose IoU) and the R40 / strict-IoU result dict.

    gt_annos / dt_annos: one dict per frame with camera-frame fields `name, truncated, occluded, alpha,
    bbox (N, 4), dimensions (N, 3) l h w, location (N, 3) bottom centre, rotation_y` (+ `score` for
    detections). current_classes: names ('Car') or indices (0) of Car, Pedestrian, Cyclist, Van,
    Person_sitting, Truck. Dict keys: `<Cls>_{3d,bev,image}/{easy,moderate,hard}_R40`, plus
    `<Cls>_aos/..._R40` when detections carry alpha.
    """
    _check_annos(gt_annos, "gt_annos", GT_KEYS)
    _check_annos(dt_annos, "dt_annos", DT_KEYS)
    if len(gt_annos) != len(dt_annos):
        raise DatasetError(f"gt_annos and dt_annos need one dict per frame each, "
                           f"got {len(gt_annos)} and {len(dt_annos)}")
    classes = _class_indices(current_classes)
    min_overlaps = official_min_overlaps()[:, :, classes]
    compute_aos = _aos_available(dt_annos)
    (ap_bbox, ap_bev, ap_3d, ap_aos, ap_bbox_r40, ap_bev_r40, ap_3d_r40, ap_aos_r40) = do_eval(
        gt_annos, dt_annos, classes, min_overlaps, compute_aos, PR_detail_dict=PR_detail_dict)
    result, ret_dict = "", {}
    for j, cls in enumerate(classes):
        name = CLASS_TO_NAME[cls]
        for i in range(min_overlaps.shape[0]):
            thresholds = "{:.2f}, {:.2f}, {:.2f}".format(*min_overlaps[i, :, j])
            result += _format_block(f"{name} AP@{thresholds}:", ap_bbox[j, :, i], ap_bev[j, :, i], ap_3d[j, :, i],
                                    ap_aos[j, :, i] if compute_aos else None)
            result += _format_block(f"{name} AP_R40@{thresholds}:", ap_bbox_r40[j, :, i], ap_bev_r40[j, :, i],
                                    ap_3d_r40[j, :, i], ap_aos_r40[j, :, i] if compute_aos else None)
            if i != 0:
                continue
            metrics = [("aos", ap_aos_r40)] if compute_aos else []
            metrics += [("3d", ap_3d_r40), ("bev", ap_bev_r40), ("image", ap_bbox_r40)]
            for metric_name, values in metrics:
                for d, difficulty in enumerate(("easy", "moderate", "hard")):
                    ret_dict[f"{name}_{metric_name}/{difficulty}_R40"] = values[j, d, 0]
    return result, ret_dict
