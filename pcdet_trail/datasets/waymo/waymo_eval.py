"""Waymo Open Dataset detection metrics (3D AP / APH, LEVEL_1 / LEVEL_2) without TensorFlow.

Same interface as OpenPCDet's `pcdet/datasets/waymo/waymo_eval.py`
(`OpenPCDetWaymoDetectionMetricsEstimator().waymo_evaluation(...)`), with the metric of waymo-open-dataset's
`detection_metrics` (config: OBJECT_TYPE breakdown, levels 1 and 2, Hungarian matcher, 3D boxes,
IoU thresholds Vehicle 0.7 / Pedestrian 0.5 / Sign 0.5 / Cyclist 0.5, score cutoffs 0.00, 0.01, ..., 1.00):

* per frame and per object type, at each score cutoff c the predictions with score >= c are matched to the
  ground truth by a maximum-weight assignment whose weights are round(IoU * 1e6), a pair being allowed
  only when IoU >= the type's threshold (scipy's `linear_sum_assignment`);
* a matched prediction is a TP whatever its ground truth's level, an unmatched one an FP; an unmatched
  ground truth is an FN at level L when its difficulty <= L (LEVEL_2 therefore adds the <= 5-point boxes);
* TP, FP, FN and the heading accuracy sum are added over frames; precision = TP / (TP + FP) (0 when no
  prediction), recall = TP / (TP + FN), precision is set to 1 where recall is 0, and the heading-weighted
  precision uses sum(h) / (TP + FP) with h = max(0, 1 - |dtheta| / pi), dtheta wrapped to [0, pi];
* AP is the area under the max-precision envelope of the (recall, precision) points plus (0, 1): walking
  from high to low recall, the envelope is sampled at least every 0.05 of recall, the recall-0 point takes
  the largest real precision, and the curve is integrated with the trapezoid rule (waymo's
  `ComputeMeanAveragePrecision`, desired_recall_delta 0.05). APH is the same with the weighted precision.

The matching decomposes over the connected components of the "IoU >= threshold" graph: a component with
one candidate pair (almost all of them) is matched at every cutoff its prediction passes, so only the
components with competing pairs are solved by `linear_sum_assignment`, once per distinct prediction subset.
Equal-weight assignments may be broken differently from waymo's C++ Hungarian; that can only change APH,
and only when tied candidates have different headings.
"""
from __future__ import annotations

import argparse
import logging
from typing import Dict, List, Sequence, Tuple

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from pcdet_trail.ops.iou3d_nms.iou3d_nms_utils import boxes_bev_intersection
from pcdet_trail.utils.errors import DatasetError, PcdetTrailError, UsageError
from pcdet_trail.utils.pickle_io import load_pickle

WAYMO_CLASSES = ["unknown", "Vehicle", "Pedestrian", "Sign", "Cyclist"]
WAYMO_TYPE_NAMES = {1: "VEHICLE", 2: "PEDESTRIAN", 3: "SIGN", 4: "CYCLIST"}
IOU_THRESHOLDS = [0.0, 0.7, 0.5, 0.5, 0.5]
LEVELS = (1, 2)
DESIRED_RECALL_DELTA = 0.05
MIN_BOX_DIM = 1e-2  # waymo: a box with a side <= 1 cm has IoU 0
QUANTIZATION = 1000 * 1000  # waymo's kMaxIoU: matching weights are round(IoU * 1e6)

logger = logging.getLogger("pcdet_trail")


def limit_period(val: np.ndarray, offset: float = 0.5, period: float = np.pi) -> np.ndarray:
    """Wrap angles into [-offset * period, (1 - offset) * period)."""
    return val - np.floor(val / period + offset) * period


def score_cutoffs() -> np.ndarray:
    """The 101 float32 score cutoffs 0.00, 0.01, ..., 0.99, 1.00 of OpenPCDet's metric config."""
    return np.array([x * 0.01 for x in range(100)] + [1.0], dtype=np.float32)


# ----------------------------------------------------------------------------------------------------
# geometry
# ----------------------------------------------------------------------------------------------------
def boxes_iou3d_waymo(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """(N, M) float64 3D IoU of LiDAR boxes (N, 7) and (M, 7) [x, y, z, dx, dy, dz, heading], z = centre.

    Rotated BEV intersection x z-overlap over the union volume; 0 for boxes with a side <= 1 cm.
    """
    a = np.asarray(boxes_a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(boxes_b, dtype=np.float64).reshape(-1, 7)
    if a.shape[0] == 0 or b.shape[0] == 0:
        return np.zeros((a.shape[0], b.shape[0]))
    inter_bev = boxes_bev_intersection(a, b)  # (N, M)
    z_low = np.maximum(a[:, None, 2] - a[:, None, 5] / 2, b[None, :, 2] - b[None, :, 5] / 2)
    z_high = np.minimum(a[:, None, 2] + a[:, None, 5] / 2, b[None, :, 2] + b[None, :, 5] / 2)
    inter = inter_bev * np.clip(z_high - z_low, 0, None)
    union = np.prod(a[:, 3:6], axis=1)[:, None] + np.prod(b[:, 3:6], axis=1)[None, :] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(union > 1e-6, inter / union, 0.0)
    tiny = (a[:, 3:6] <= MIN_BOX_DIM).any(axis=1)[:, None] | (b[:, 3:6] <= MIN_BOX_DIM).any(axis=1)[None, :]
    return np.clip(np.where(tiny, 0.0, iou), 0.0, 1.0)


def heading_accuracy(pd_heading: np.ndarray, gt_heading: np.ndarray) -> np.ndarray:
    """max(0, 1 - |dtheta| / pi) with dtheta the heading error wrapped to [0, pi]."""
    diff = np.abs(limit_period(np.asarray(pd_heading, np.float64), 0.5, 2 * np.pi)
                  - limit_period(np.asarray(gt_heading, np.float64), 0.5, 2 * np.pi))
    diff = np.where(diff > np.pi, 2 * np.pi - diff, diff)
    return np.clip(1.0 - diff / np.pi, 0.0, 1.0)


# ----------------------------------------------------------------------------------------------------
# matching: TP / FP / FN counts per score cutoff
# ----------------------------------------------------------------------------------------------------
def _frame_slices(frame_ids: np.ndarray) -> Dict[int, np.ndarray]:
    """frame id -> row indices with that id."""
    order = np.argsort(frame_ids, kind="stable")
    uniq, starts = np.unique(frame_ids[order], return_index=True)
    return dict(zip(uniq.tolist(), np.split(order, starts[1:])))


def _candidate_pairs(pd_frame, pd_boxes, gt_frame, gt_boxes, iou_thresh) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All (pred, gt) pairs of one type within a frame with IoU >= iou_thresh: (pd_idx, gt_idx, weight)."""
    pd_rows, gt_rows, weights = [], [], []
    pd_by_frame, gt_by_frame = _frame_slices(pd_frame), _frame_slices(gt_frame)
    for frame in sorted(pd_by_frame.keys() & gt_by_frame.keys()):
        pm, gm = pd_by_frame[frame], gt_by_frame[frame]
        iou = boxes_iou3d_waymo(pd_boxes[pm], gt_boxes[gm]).astype(np.float32)  # waymo caches IoU in float
        rows, cols = np.nonzero(iou >= np.float32(iou_thresh))
        pd_rows.append(pm[rows])
        gt_rows.append(gm[cols])
        weights.append(np.round(iou[rows, cols].astype(np.float64) * QUANTIZATION))
    if not pd_rows:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    return np.concatenate(pd_rows), np.concatenate(gt_rows), np.concatenate(weights)


def _solve_component(pd_idx, gt_idx, weight, pd_active_until) -> List[Tuple[int, int, np.ndarray, np.ndarray]]:
    """Hungarian matching of one component for each distinct prediction subset.

    Returns [(first_cutoff, end_cutoff, matched_pd, matched_gt)]: the matching for cutoffs in [first, end).
    """
    pds, pd_local = np.unique(pd_idx, return_inverse=True)
    gts, gt_local = np.unique(gt_idx, return_inverse=True)
    dense = np.zeros((len(pds), len(gts)))
    dense[pd_local, gt_local] = weight
    until = pd_active_until[pds]  # a prediction takes part at cutoffs k < until
    out, start = [], 0
    for end in np.unique(until):
        if end <= start:
            continue
        rows = np.flatnonzero(until >= end)
        r, c = linear_sum_assignment(dense[rows], maximize=True)
        ok = dense[rows[r], c] > 0
        out.append((start, end, pds[rows[r[ok]]], gts[c[ok]]))
        start = end
    return out


class CutoffCounts:
    """Per score cutoff sums of matched pairs, heading accuracy and matched ground truth per level."""

    def __init__(self, num_cutoffs: int):
        self.num_cutoffs = num_cutoffs
        self._diff = {"tp": np.zeros(num_cutoffs + 1), "ha": np.zeros(num_cutoffs + 1),
                      **{f"gt_l{level}": np.zeros(num_cutoffs + 1) for level in LEVELS}}

    def add(self, first: np.ndarray, end: np.ndarray, ha: np.ndarray, gt_level: np.ndarray) -> None:
        """Add matched pairs that hold for cutoffs k in [first, end) (arrays of equal length)."""
        for key, values in (("tp", np.ones_like(ha)), ("ha", ha),
                            *((f"gt_l{lv}", (gt_level <= lv).astype(np.float64)) for lv in LEVELS)):
            np.add.at(self._diff[key], first, values)
            np.add.at(self._diff[key], end, -values)

    def get(self, key: str) -> np.ndarray:
        return np.cumsum(self._diff[key])[:self.num_cutoffs]


def _matched_pairs(pd_idx, gt_idx, weight, active_until, num_pd: int, num_gt: int):
    """Matches of all cutoffs as (first_cutoff, end_cutoff, pd, gt) arrays: pd-gt matched for k in [first, end).

    pd_idx / gt_idx / weight (E,) are the candidate pairs; active_until (num_pd,) is the number of cutoffs
    each prediction passes.
    """
    graph = coo_matrix((np.ones(len(pd_idx)), (pd_idx, num_pd + gt_idx)), shape=(num_pd + num_gt,) * 2)
    comp = connected_components(graph, directed=False)[1][pd_idx]
    single = np.bincount(comp)[comp] == 1  # one candidate pair: matched whenever its prediction is active
    first, end = [np.zeros(single.sum(), np.int64)], [active_until[pd_idx[single]]]
    mp, mg = [pd_idx[single]], [gt_idx[single]]
    shared = np.flatnonzero(~single)
    shared = shared[np.argsort(comp[shared], kind="stable")]
    for edges in np.split(shared, np.flatnonzero(np.diff(comp[shared])) + 1) if len(shared) else []:
        for k0, k1, pds, gts in _solve_component(pd_idx[edges], gt_idx[edges], weight[edges], active_until):
            first.append(np.full(len(pds), k0))
            end.append(np.full(len(pds), k1))
            mp.append(pds)
            mg.append(gts)
    return np.concatenate(first), np.concatenate(end), np.concatenate(mp), np.concatenate(mg)


def match_type(pd_frame, pd_boxes, pd_score, gt_frame, gt_boxes, gt_difficulty, iou_thresh,
               cutoffs: np.ndarray) -> Dict[str, np.ndarray]:
    """TP, FP, FN (per level) and heading-accuracy sums at each cutoff, for the boxes of one object type."""
    active_until = np.searchsorted(cutoffs, pd_score.astype(np.float32), side="right")  # active at k < this
    pd_idx, gt_idx, weight = _candidate_pairs(pd_frame, pd_boxes, gt_frame, gt_boxes, iou_thresh)
    counts = CutoffCounts(len(cutoffs))
    if len(pd_idx):
        first, end, mp, mg = _matched_pairs(pd_idx, gt_idx, weight, active_until, len(pd_score), len(gt_boxes))
        counts.add(first, end, heading_accuracy(pd_boxes[mp, 6], gt_boxes[mg, 6]), gt_difficulty[mg])
    tp = counts.get("tp")
    num_active = np.bincount(active_until, minlength=len(cutoffs) + 1)[::-1].cumsum()[::-1][1:]
    result = {"tp": tp, "fp": num_active - tp, "ha": counts.get("ha")}
    for level in LEVELS:
        result[f"fn_l{level}"] = (gt_difficulty <= level).sum() - counts.get(f"gt_l{level}")
    return result


# ----------------------------------------------------------------------------------------------------
# precision / recall and AP
# ----------------------------------------------------------------------------------------------------
def compute_mean_average_precision(precisions: np.ndarray, recalls: np.ndarray,
                                   max_recall_delta: float = DESIRED_RECALL_DELTA) -> float:
    """waymo's AP: trapezoid area under the max-precision envelope, sampled every <= max_recall_delta."""
    recall_to_precision = {0.0: 1.0}
    for p, r in zip(np.asarray(precisions, np.float32).tolist(), np.asarray(recalls, np.float32).tolist()):
        recall_to_precision[r] = max(recall_to_precision.get(r, 0.0), p)
    points = []  # (precision, recall), recall descending
    delta, gap = np.float32(max_recall_delta), np.float32(max_recall_delta) + np.float32(1e-6)  # float, as waymo
    last_recall, max_precision = np.float32(0.0), 0.0
    for recall in sorted(recall_to_precision, reverse=True):
        while last_recall - np.float32(recall) > gap:
            last_recall = last_recall - delta
            points.append((max_precision, float(last_recall)))
        max_precision = max(recall_to_precision[recall], max_precision)
        points.append((max_precision, recall))
        last_recall = np.float32(recall)
    if len(points) >= 2:
        points[-1] = (points[-2][0], points[-1][1])  # the (0, 1) point is fake: use the real max precision
    return float(sum(0.5 * (r0 - r1) * (p0 + p1) for (p0, r0), (p1, r1) in zip(points[:-1], points[1:])))


def ap_aph_from_counts(tp: np.ndarray, fp: np.ndarray, fn: np.ndarray, ha: np.ndarray) -> Tuple[float, float]:
    """(AP, APH) from per-cutoff TP, FP, FN and heading-accuracy sums."""
    tp, fp, fn, ha = (np.asarray(x, np.float64) for x in (tp, fp, fn, ha))
    num_pd, num_gt = tp + fp, tp + fn
    with np.errstate(divide="ignore", invalid="ignore"):
        precision = np.where(num_pd > 0, tp / num_pd, 0.0)
        precision_ha = np.where(num_pd > 0, ha / num_pd, 0.0)
        recall = np.where(num_gt > 0, tp / num_gt, 0.0)
    no_recall = recall.astype(np.float32) == 0
    precision[no_recall] = 1.0
    precision_ha[no_recall] = 1.0
    return compute_mean_average_precision(precision, recall), compute_mean_average_precision(precision_ha, recall)


def compute_detection_metrics(pd_frame, pd_boxes, pd_type, pd_score, gt_frame, gt_boxes, gt_type,
                              gt_difficulty) -> Dict[str, float]:
    """`OBJECT_TYPE_TYPE_<T>_LEVEL_<L>/{AP,APH,APL}` for every object type and level (APL = AP: no LET)."""
    cutoffs = score_cutoffs()
    out = {}
    for t, type_name in WAYMO_TYPE_NAMES.items():
        pm, gm = pd_type == t, gt_type == t
        counts = match_type(pd_frame[pm], pd_boxes[pm], pd_score[pm], gt_frame[gm], gt_boxes[gm],
                            gt_difficulty[gm], IOU_THRESHOLDS[t], cutoffs)
        for level in LEVELS:
            ap, aph = ap_aph_from_counts(counts["tp"], counts["fp"], counts[f"fn_l{level}"], counts["ha"])
            name = f"OBJECT_TYPE_TYPE_{type_name}_LEVEL_{level}"
            out[f"{name}/AP"], out[f"{name}/APH"], out[f"{name}/APL"] = ap, aph, ap
    return out


# ----------------------------------------------------------------------------------------------------
# OpenPCDet interface
# ----------------------------------------------------------------------------------------------------
def _fakelidar_to_lidar(boxes: np.ndarray) -> np.ndarray:
    """Old 'fake LiDAR' boxes [x, y, z_bottom, w, l, h, r] -> [x, y, z_centre, l, w, h, -(r + pi/2)]."""
    w, l, h, r = boxes[:, 3:4], boxes[:, 4:5], boxes[:, 5:6], boxes[:, 6:7]
    centre = boxes[:, 0:3] + np.concatenate([np.zeros_like(h), np.zeros_like(h), h / 2], axis=1)
    return np.concatenate([centre, l, w, h, -(r + np.pi / 2)], axis=-1)


def _type_index(names: Sequence[str], where: str) -> List[int]:
    unknown = sorted({str(n) for n in names} - set(WAYMO_CLASSES))
    if unknown:
        raise DatasetError(f"{where}: unknown Waymo class name(s) {unknown}; expected names in {WAYMO_CLASSES}")
    return [WAYMO_CLASSES.index(n) for n in names]


def _boxes_array(value, num: int, where: str) -> np.ndarray:
    """(num, 7) float64 first box columns of an (num, 7+) array; ValueError naming `where` otherwise."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.size == 0 and num == 0:
        return np.zeros((0, 7))
    if arr.ndim != 2 or arr.shape[0] != num or arr.shape[1] < 7:
        raise DatasetError(f"{where}: expected shape ({num}, 7+) [x, y, z, dx, dy, dz, heading, ...], got {arr.shape}")
    return arr[:, :7]


def _concat(parts: List[np.ndarray], dtype) -> np.ndarray:
    return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)


def _require(info: dict, keys: Sequence[str], where: str) -> None:
    missing = [k for k in keys if k not in info]
    if missing:
        raise DatasetError(f"{where} is missing key(s) {missing}")


class OpenPCDetWaymoDetectionMetricsEstimator:
    """OpenPCDet's Waymo evaluator, computed with numpy / scipy instead of TensorFlow."""
    WAYMO_CLASSES = WAYMO_CLASSES

    def generate_waymo_type_results(self, infos: Sequence[dict], class_names: Sequence[str], is_gt: bool = False,
                                    fake_gt_infos: bool = True):
        """Flatten per-frame infos into (frame_id, boxes3d (N, 7), obj_type, score, overlap_nlz, difficulty).

        Ground truth: keeps `name in class_names` and `num_points_in_gt > 0`; difficulty 0 becomes LEVEL_1
        when num_points_in_gt > 5 and LEVEL_2 otherwise. Inputs are not modified.
        """
        frame_id, boxes3d, obj_type, score, difficulty = [], [], [], [], []
        for frame_index, info in enumerate(infos):
            where = f"{'gt' if is_gt else 'prediction'}_infos[{frame_index}]"
            if is_gt and "annos" in info:
                info = info["annos"]
            if is_gt:
                _require(info, ["name", "gt_boxes_lidar", "difficulty"], where)
                if "num_points_in_gt" not in info:
                    raise DatasetError(f"{where} has no 'num_points_in_gt': re-create the Waymo infos "
                                       "(needed to split LEVEL_1 / LEVEL_2)")
                names = np.asarray(info["name"])
                points = np.asarray(info["num_points_in_gt"])
                level = np.asarray(info["difficulty"]).astype(np.int64).copy()
                level[(level == 0) & (points > 5)] = 1
                level[(level == 0) & (points <= 5)] = 2
                mask = np.isin(names, list(class_names)) & (points > 0)
                boxes = _boxes_array(info["gt_boxes_lidar"], len(names), f"{where}['gt_boxes_lidar']")
                boxes = _fakelidar_to_lidar(boxes) if fake_gt_infos else boxes
                names, boxes, level, frame_score = names[mask], boxes[mask], level[mask], np.ones(mask.sum())
            else:
                _require(info, ["name", "score", "boxes_lidar"], where)
                names = np.asarray(info["name"])
                boxes = _boxes_array(info["boxes_lidar"], len(names), f"{where}['boxes_lidar']")
                level, frame_score = np.zeros(len(names), np.int64), np.asarray(info["score"], np.float64)
            obj_type += _type_index(names, where)
            boxes3d.append(boxes)
            score.append(frame_score)
            difficulty.append(level)
            frame_id.append(np.full(len(names), frame_index, dtype=np.int64))
        boxes3d = np.concatenate(boxes3d, axis=0) if boxes3d else np.zeros((0, 7))
        boxes3d[:, -1] = limit_period(boxes3d[:, -1], offset=0.5, period=np.pi * 2)
        num = boxes3d.shape[0]
        return (_concat(frame_id, np.int64), boxes3d, np.array(obj_type, dtype=np.int64).reshape(num),
                _concat(score, np.float64), np.zeros(num, dtype=bool), _concat(difficulty, np.int8))

    def mask_by_distance(self, distance_thresh: float, boxes_3d: np.ndarray, *args):
        """Keep boxes whose BEV distance to the origin is < distance_thresh + 0.5 (and the matching rows of args)."""
        mask = np.linalg.norm(boxes_3d[:, 0:2], axis=1) < distance_thresh + 0.5
        return tuple([boxes_3d[mask]] + [arg[mask] for arg in args])

    def waymo_evaluation(self, prediction_infos: Sequence[dict], gt_infos: Sequence[dict],
                         class_name: Sequence[str], distance_thresh: float = 1000,
                         fake_gt_infos: bool = True) -> Dict[str, List[float]]:
        """Waymo AP / APH / APL per type and level, each value as a 1-element list as OpenPCDet returns it.

        prediction_infos: per frame `{name, score, boxes_lidar (N, 7+)}`; gt_infos: per frame annos
        `{name, gt_boxes_lidar (N, 7 or 9), difficulty, num_points_in_gt}` (or info dicts holding them
        under 'annos'), in the same frame order. Scores above 1 are squashed by a sigmoid.
        """
        if len(prediction_infos) != len(gt_infos):
            raise DatasetError(f"prediction_infos and gt_infos need one entry per frame each, "
                               f"got {len(prediction_infos)} vs {len(gt_infos)}")
        pd_frame, pd_boxes, pd_type, pd_score, _, _ = self.generate_waymo_type_results(
            prediction_infos, class_name, is_gt=False)
        gt_frame, gt_boxes, gt_type, _, _, gt_diff = self.generate_waymo_type_results(
            gt_infos, class_name, is_gt=True, fake_gt_infos=fake_gt_infos)
        pd_boxes, pd_frame, pd_type, pd_score = self.mask_by_distance(distance_thresh, pd_boxes, pd_frame, pd_type,
                                                                      pd_score)
        gt_boxes, gt_frame, gt_type, gt_diff = self.mask_by_distance(distance_thresh, gt_boxes, gt_frame, gt_type,
                                                                     gt_diff)
        logger.info("Waymo evaluation: %d predictions vs %d ground truth (LEVEL_1 %d, LEVEL_2 %d)",
                    len(pd_boxes), len(gt_boxes), (gt_diff == 1).sum(), (gt_diff == 2).sum())
        if pd_score.size and pd_score.max() > 1:
            logger.warning("Waymo evaluation only supports normalized scores: applying a sigmoid")
            pd_score = 1 / (1 + np.exp(-pd_score))
        boxes = (pd_boxes.astype(np.float32), gt_boxes.astype(np.float32))  # the metric ops take float32 tensors
        metrics = compute_detection_metrics(pd_frame, boxes[0], pd_type, pd_score.astype(np.float32),
                                            gt_frame, boxes[1], gt_type, gt_diff)
        return {key: [value] for key, value in metrics.items()}


def main(argv: Sequence[str] = None) -> Dict[str, List[float]]:
    parser = argparse.ArgumentParser(description="Waymo AP / APH of OpenPCDet result.pkl against Waymo infos")
    parser.add_argument("--pred_infos", type=str, required=True, help="result.pkl (list of per-frame det annos)")
    parser.add_argument("--gt_infos", type=str, required=True, help="waymo infos pkl (list of per-frame infos)")
    parser.add_argument("--class_names", type=str, nargs="+", default=["Vehicle", "Pedestrian", "Cyclist"])
    parser.add_argument("--sampled_interval", type=int, default=5, help="sampled interval for GT sequences")
    args = parser.parse_args(argv)
    if args.sampled_interval < 1:
        raise UsageError(f"--sampled_interval must be >= 1, got {args.sampled_interval}")
    pred_infos = load_pickle(args.pred_infos, list, what="--pred_infos")
    gt_infos = load_pickle(args.gt_infos, list, what="--gt_infos")
    gt_annos = []
    for info in gt_infos[::args.sampled_interval]:
        _require(info, ["annos"], "--gt_infos entry")
        gt_annos.append(dict(info["annos"], frame_id=info.get("frame_id")))
    waymo_ap = OpenPCDetWaymoDetectionMetricsEstimator().waymo_evaluation(
        pred_infos, gt_annos, class_name=args.class_names, distance_thresh=1000, fake_gt_infos=False)
    print("".join(f"{key}: {value[0]:.4f} \n" for key, value in waymo_ap.items()))
    return waymo_ap


if __name__ == "__main__":
    try:
        main()
    except PcdetTrailError as err:  # bad input: one line, no traceback
        raise SystemExit(f"waymo_eval: error: {err}")
