"""Speed of the CPU evaluators on KITTI-val-sized and Waymo-sized synthetic sets.

KITTI: 3769 frames, about 10 labelled objects each (Car / Pedestrian / Cyclist / Van / Person_sitting /
Truck / DontCare), detections = jittered GT (some with flipped heading) + false positives with scores;
`get_official_eval_result` for the 3 classes; goal <= 60 s on 2 cores.
Waymo: the same number of frames in the LiDAR frame (Vehicle / Pedestrian / Cyclist); our
`waymo_evaluation` against a straightforward reference measured in the same run (per frame, per score
cutoff, per type: one Hungarian matching on the full IoU matrix).

    python benchmarks/bench_eval.py [--frames 3769] [--repeats 1]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np
from scipy.optimize import linear_sum_assignment

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(REPO))
KITTI_CLASSES = ["Car", "Pedestrian", "Cyclist", "Van", "Person_sitting", "Truck"]
KITTI_CLASS_P = [0.62, 0.18, 0.07, 0.07, 0.02, 0.04]
KITTI_DIMS = {"Car": (3.9, 1.55, 1.6), "Pedestrian": (0.8, 1.75, 0.65), "Cyclist": (1.75, 1.7, 0.6),
              "Van": (5.0, 2.2, 1.9), "Person_sitting": (0.8, 1.25, 0.6), "Truck": (10.0, 3.2, 2.5)}
FOCAL, CU, CV, IMG_W, IMG_H = 721.5, 609.6, 172.9, 1242.0, 375.0


def _project_bbox(loc: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """Approximate 2D boxes (N, 4) of camera boxes: loc (N, 3) bottom centre, dims (N, 3) l h w."""
    z = np.maximum(loc[:, 2], 1.0)
    half_w = 0.5 * FOCAL * np.maximum(dims[:, 0], dims[:, 2]) / z
    u = CU + FOCAL * loc[:, 0] / z
    v_bottom = CV + FOCAL * loc[:, 1] / z
    v_top = CV + FOCAL * (loc[:, 1] - dims[:, 1]) / z
    box = np.stack([u - half_w, v_top, u + half_w, v_bottom], axis=1)
    box[:, [0, 2]] = np.clip(box[:, [0, 2]], 0, IMG_W)
    box[:, [1, 3]] = np.clip(box[:, [1, 3]], 0, IMG_H)
    return box


def _kitti_objects(rng: np.random.Generator, names: np.ndarray) -> Dict[str, np.ndarray]:
    n = len(names)
    dims = np.array([KITTI_DIMS[c] for c in names]).reshape(-1, 3) * rng.uniform(0.9, 1.1, (n, 3))
    loc = np.stack([rng.uniform(-12, 12, n), rng.normal(1.65, 0.05, n), rng.uniform(4, 55, n)], axis=1)
    ry = rng.uniform(-np.pi, np.pi, n)
    return {"dimensions": dims, "location": loc, "rotation_y": ry}


def _kitti_frame_gt(rng: np.random.Generator) -> Dict[str, np.ndarray]:
    num = rng.poisson(9) + 1
    names = rng.choice(KITTI_CLASSES, size=num, p=KITTI_CLASS_P)
    obj = _kitti_objects(rng, names)
    num_dc = rng.integers(0, 3)
    dc_bbox = np.stack([rng.uniform(0, 1100, num_dc), rng.uniform(120, 200, num_dc)], axis=1)
    dc_bbox = np.concatenate([dc_bbox, dc_bbox + rng.uniform(15, 80, (num_dc, 2))], axis=1)
    bbox = np.concatenate([_project_bbox(obj["location"], obj["dimensions"]), dc_bbox]).astype(np.float32)
    ry = np.concatenate([obj["rotation_y"], -10 * np.ones(num_dc)])
    alpha = np.concatenate([obj["rotation_y"] - np.arctan2(obj["location"][:, 0], obj["location"][:, 2]),
                            -10 * np.ones(num_dc)])
    return {
        "name": np.concatenate([names, ["DontCare"] * num_dc]),
        "truncated": np.concatenate([rng.choice([0.0, 0.0, 0.0, 0.2, 0.4, 0.6], num), -np.ones(num_dc)]),
        "occluded": np.concatenate([rng.integers(0, 4, num), -np.ones(num_dc)]).astype(np.float64),
        "alpha": alpha, "bbox": bbox,
        "dimensions": np.concatenate([obj["dimensions"], -np.ones((num_dc, 3))]),
        "location": np.concatenate([obj["location"], -1000 * np.ones((num_dc, 3))]),
        "rotation_y": ry, "score": -np.ones(num + num_dc),
    }


def _kitti_frame_dt(rng: np.random.Generator, gt: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
    keep = (gt["name"] != "DontCare") & (rng.random(len(gt["name"])) < 0.85)
    names = gt["name"][keep].copy()
    names[np.isin(names, ["Van", "Truck"])] = "Car"
    names[names == "Person_sitting"] = "Pedestrian"
    n_tp = int(keep.sum())
    loc = gt["location"][keep] + rng.normal(0, 0.1, (n_tp, 3)) * [1, 0.3, 1]
    dims = gt["dimensions"][keep] * rng.normal(1, 0.03, (n_tp, 3))
    ry = gt["rotation_y"][keep] + rng.normal(0, 0.1, n_tp) + np.pi * (rng.random(n_tp) < 0.1)
    score = np.clip(rng.normal(0.75, 0.15, n_tp), 0.05, 1.0)
    n_fp = rng.poisson(5)
    fp_names = rng.choice(["Car", "Pedestrian", "Cyclist"], size=n_fp, p=[0.6, 0.25, 0.15])
    fp = _kitti_objects(rng, fp_names)
    names = np.concatenate([names, fp_names])
    loc = np.concatenate([loc, fp["location"]])
    dims = np.concatenate([dims, fp["dimensions"]])
    ry = np.concatenate([ry, fp["rotation_y"]])
    score = np.concatenate([score, rng.uniform(0.05, 0.6, n_fp)])
    bbox = (_project_bbox(loc, dims) + rng.normal(0, 2.0, (len(names), 4))).astype(np.float32)
    return {
        "name": names, "truncated": np.zeros(len(names)), "occluded": np.zeros(len(names)),
        "alpha": (ry - np.arctan2(loc[:, 0], loc[:, 2])).astype(np.float32), "bbox": bbox,
        "dimensions": dims.astype(np.float32), "location": loc.astype(np.float32),
        "rotation_y": ry.astype(np.float32), "score": score.astype(np.float32),
    }


def make_kitti_annos(num_frames: int, seed: int = 0) -> Tuple[List[dict], List[dict]]:
    """Synthetic KITTI camera-frame (gt_annos, dt_annos), one dict per frame."""
    rng = np.random.default_rng(seed)
    gt_annos = [_kitti_frame_gt(rng) for _ in range(num_frames)]
    dt_annos = [_kitti_frame_dt(rng, gt) for gt in gt_annos]
    return gt_annos, dt_annos


WAYMO_DIMS = {"Vehicle": (4.6, 2.0, 1.7), "Pedestrian": (0.9, 0.85, 1.75), "Cyclist": (1.8, 0.8, 1.7)}


def _waymo_boxes(rng: np.random.Generator, names: np.ndarray) -> np.ndarray:
    n = len(names)
    dims = np.array([WAYMO_DIMS[c] for c in names]).reshape(-1, 3) * rng.uniform(0.85, 1.15, (n, 3))
    centre = np.stack([rng.uniform(-70, 70, n), rng.uniform(-70, 70, n), rng.normal(0.9, 0.2, n)], axis=1)
    return np.concatenate([centre, dims, rng.uniform(-np.pi, np.pi, (n, 1))], axis=1)


def make_waymo_infos(num_frames: int, seed: int = 0, objects_per_frame: int = 30) -> Tuple[List[dict], List[dict]]:
    """Synthetic (prediction_infos, gt_annos) in OpenPCDet's Waymo format, LiDAR-frame boxes."""
    rng = np.random.default_rng(seed)
    preds, gts = [], []
    for idx in range(num_frames):
        num = rng.poisson(objects_per_frame) + 1
        names = rng.choice(list(WAYMO_DIMS), size=num, p=[0.7, 0.25, 0.05])
        boxes = _waymo_boxes(rng, names)
        gts.append({"name": names, "gt_boxes_lidar": boxes, "difficulty": rng.choice([0, 0, 0, 2], num),
                    "num_points_in_gt": rng.integers(0, 200, num), "frame_id": f"seq_{idx:03d}"})
        keep = rng.random(num) < 0.85
        det = boxes[keep] + np.concatenate([rng.normal(0, 0.12, (keep.sum(), 3)),
                                            np.zeros((keep.sum(), 4))], axis=1)
        det[:, 3:6] *= rng.normal(1, 0.04, (keep.sum(), 3))
        det[:, 6] += rng.normal(0, 0.1, keep.sum()) + np.pi * (rng.random(keep.sum()) < 0.1)
        dup_idx = np.flatnonzero(rng.random(len(det)) < 0.1)  # near-duplicates: matching conflicts
        dup = det[dup_idx] + [0.3, 0.3, 0, 0, 0, 0, 0]
        n_fp = rng.poisson(objects_per_frame // 5)
        fp_names = rng.choice(list(WAYMO_DIMS), size=n_fp)
        det_names = np.concatenate([names[keep], names[keep][dup_idx], fp_names])
        det_boxes = np.concatenate([det, dup, _waymo_boxes(rng, fp_names)])
        score = np.concatenate([np.clip(rng.normal(0.7, 0.15, keep.sum()), 0.01, 1.0),
                                rng.uniform(0.1, 0.7, len(dup_idx)), rng.uniform(0, 0.6, n_fp)])
        preds.append({"name": det_names, "score": score.astype(np.float32), "boxes_lidar": det_boxes.astype(np.float32),
                      "frame_id": f"seq_{idx:03d}"})
    return preds, gts


# ----------------------------------------------------------------------------------------------------
# straightforward Waymo reference (timed in the same run)
# ----------------------------------------------------------------------------------------------------
def waymo_reference_ap(pd_frame, pd_boxes, pd_type, pd_score, gt_frame, gt_boxes, gt_type, gt_diff) -> Dict[str, float]:
    """Per frame, per score cutoff, per type: Hungarian on the full 3D IoU matrix; AP / APH as waymo."""
    from pcdet_trail.datasets.waymo import waymo_eval as we
    cutoffs = we.score_cutoffs()
    out = {}
    for t in range(1, 5):
        tp = np.zeros(len(cutoffs)); fp = np.zeros(len(cutoffs)); ha = np.zeros(len(cutoffs))
        fn = {1: np.zeros(len(cutoffs)), 2: np.zeros(len(cutoffs))}
        thresh = np.float32(we.IOU_THRESHOLDS[t])
        for f in np.union1d(pd_frame, gt_frame):
            pm = np.flatnonzero((pd_frame == f) & (pd_type == t))
            gm = np.flatnonzero((gt_frame == f) & (gt_type == t))
            iou = we.boxes_iou3d_waymo(pd_boxes[pm], gt_boxes[gm]).astype(np.float32)
            for k, c in enumerate(cutoffs):
                act = pm[pd_score[pm] >= c]
                sub = iou[pd_score[pm] >= c]
                weight = np.where(sub >= thresh, np.round(sub.astype(np.float64) * 1e6), 0)
                matched_gt = np.zeros(len(gm), bool)
                if sub.size:
                    rows, cols = linear_sum_assignment(weight, maximize=True)
                    ok = weight[rows, cols] > 0
                    rows, cols = rows[ok], cols[ok]
                    matched_gt[cols] = True
                    tp[k] += len(rows)
                    ha[k] += we.heading_accuracy(pd_boxes[act[rows], 6], gt_boxes[gm[cols], 6]).sum()
                fp[k] += len(act) - matched_gt.sum()
                for level in (1, 2):
                    fn[level][k] += ((~matched_gt) & (gt_diff[gm] <= level)).sum()
        for level in (1, 2):
            ap, aph = we.ap_aph_from_counts(tp, fp, fn[level], ha)
            name = f"OBJECT_TYPE_TYPE_{we.WAYMO_TYPE_NAMES[t]}_LEVEL_{level}"
            out[name + "/AP"], out[name + "/APH"] = ap, aph
    return out


def _timed(fn, repeats: int):
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=3769)
    parser.add_argument("--waymo_frames", type=int, default=None, help="default: --frames")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--skip_reference", action="store_true", help="do not time the slow Waymo reference")
    args = parser.parse_args()

    from pcdet_trail.datasets.kitti.kitti_object_eval_python import eval as kitti_eval
    from pcdet_trail.datasets.waymo import waymo_eval as we

    gt_annos, dt_annos = make_kitti_annos(args.frames, seed=0)
    small_gt, small_dt = make_kitti_annos(8, seed=1)
    start = time.perf_counter()
    kitti_eval.get_official_eval_result(small_gt, small_dt, ["Car", "Pedestrian", "Cyclist"])
    compile_s = time.perf_counter() - start
    kitti_s, (result_str, ret) = _timed(
        lambda: kitti_eval.get_official_eval_result(gt_annos, dt_annos, ["Car", "Pedestrian", "Cyclist"]), args.repeats)
    num_obj = sum(len(a["name"]) for a in gt_annos)
    num_det = sum(len(a["name"]) for a in dt_annos)

    waymo_frames = args.waymo_frames or args.frames
    preds, gts = make_waymo_infos(waymo_frames, seed=0)
    estimator = we.OpenPCDetWaymoDetectionMetricsEstimator()
    names = ["Vehicle", "Pedestrian", "Cyclist"]
    waymo_s, aps = _timed(lambda: estimator.waymo_evaluation(preds, gts, names, 1000, fake_gt_infos=False),
                          args.repeats)
    ref_s, ref = float("nan"), None
    if not args.skip_reference:
        pd = estimator.generate_waymo_type_results(preds, names, is_gt=False)
        gt = estimator.generate_waymo_type_results(gts, names, is_gt=True, fake_gt_infos=False)
        ref_s, ref = _timed(lambda: waymo_reference_ap(pd[0], pd[1], pd[2], pd[3].astype(np.float32),
                                                       gt[0], gt[1], gt[2], gt[5]), 1)
    max_diff = max(abs(aps[k][0] - ref[k]) for k in ref) if ref else float("nan")

    print(f"KITTI: {args.frames} frames, {num_obj} labelled objects, {num_det} detections; "
          f"first call incl. numba load/compile on 8 frames: {compile_s:.2f} s")
    print(f"Car 3D moderate R40 {ret['Car_3d/moderate_R40']:.4f}, Pedestrian {ret['Pedestrian_3d/moderate_R40']:.4f}, "
          f"Cyclist {ret['Cyclist_3d/moderate_R40']:.4f}")
    num_wgt = sum(len(g["name"]) for g in gts)
    num_wdt = sum(len(p["name"]) for p in preds)
    print(f"Waymo: {waymo_frames} frames, {num_wgt} GT, {num_wdt} predictions; "
          f"max |AP - reference AP| over {len(ref or {})} values: {max_diff:.2e}")
    print()
    print(f"{'task':<42}{'ours (s)':>10}{'reference (s)':>15}{'ratio':>9}")
    print(f"{'KITTI get_official_eval_result (3 classes)':<42}{kitti_s:>10.2f}{'goal 60.00':>15}"
          f"{60.0 / kitti_s:>8.1f}x")
    print(f"{'Waymo waymo_evaluation (3 classes)':<42}{waymo_s:>10.2f}{ref_s:>15.2f}{ref_s / waymo_s:>8.1f}x")


if __name__ == "__main__":
    main()
