"""Which number should the campaign compare? AP per class at every IoU threshold, and the endpoints built on it.

The official moderate mAP (3D AP R40 at IoU 0.7 / 0.5 / 0.5, mean of Car, Pedestrian, Cyclist) mixes two things a
fine-tuning run can get wrong: finding an object (AP at a loose IoU) and placing its box (how AP falls as the IoU
threshold rises). Each class weighs a third, however few instances it has (the simulated val half holds ~780
moderate Cars, ~185 Pedestrians, ~54 Cyclists). `ap_by_iou` scores one evaluation's predictions at every IoU
threshold of a grid (the devkit's matching, only the threshold changes); `endpoint_table` then gives, per endpoint,
the paired spread of two inits that must be equal (the noise) beside the positive control's paired gain (the
signal), so the protocol can be compared on the number that separates them best, next to the official one.

    python -m benchmarks.campaign posthoc --protocol v2_s800     # adds metrics[w]['ap_by_iou'] where predictions are
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

CLASSES = ("Car", "Pedestrian", "Cyclist")
IOU_GRID = tuple(round(0.05 * k, 2) for k in range(1, 20))  # 0.05, 0.10, ..., 0.95
OFFICIAL_IOU = {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5}  # the strict set of the KITTI devkit


def ap_by_iou_of_annos(gt_annos: List[dict], dt_annos: List[dict], thresholds: Sequence[float] = IOU_GRID) -> Dict:
    """{'thresholds': [...], '3d': {cls: [AP]}, 'bev': {cls: [AP]}}: moderate R40 AP x 100 of each class at each IoU
    threshold (one overlap set per threshold through the devkit's `do_eval`)."""
    from pcdet_trail.datasets.kitti.kitti_object_eval_python.eval import do_eval

    class_ids = [0, 1, 2]  # the devkit's Car, Pedestrian, Cyclist
    overlaps = np.stack([np.full((3, len(class_ids)), t) for t in thresholds])  # (T, 3 metrics, C)
    result = do_eval(gt_annos, dt_annos, class_ids, overlaps, compute_aos=False)
    bev_r40, d3_r40 = result[5], result[6]  # (C, 3 difficulties, T)
    return {"thresholds": [float(t) for t in thresholds],
            "3d": {c: [round(float(v), 4) for v in d3_r40[i, 1]] for i, c in enumerate(CLASSES)},
            "bev": {c: [round(float(v), 4) for v in bev_r40[i, 1]] for i, c in enumerate(CLASSES)}}


def ap_by_iou(result_pkl: Path, data_root: Path, thresholds: Sequence[float] = IOU_GRID) -> Dict:
    """`ap_by_iou_of_annos` for one evaluation's `result.pkl` against the val infos of `data_root`."""
    from benchmarks.campaign.stats import _val_annos

    gt, dt = _val_annos(result_pkl, data_root)
    return ap_by_iou_of_annos(gt, dt, thresholds)


def _at(curves: Dict, cls: str, iou: float, kind: str = "3d") -> Optional[float]:
    grid = curves["thresholds"]
    hits = [i for i, t in enumerate(grid) if abs(t - iou) < 1e-6]
    return curves[kind][cls][hits[0]] if hits else None


def _mean_over(curves: Dict, cls: str, low: float, high: float) -> Optional[float]:
    vals = [v for t, v in zip(curves["thresholds"], curves["3d"][cls]) if low - 1e-6 <= t <= high + 1e-6]
    return float(np.mean(vals)) if vals else None


def _official_ap(metrics: Dict, cls: str) -> Optional[float]:
    return metrics.get("ap", {}).get(cls, {}).get("3d_R40", [None, None, None])[1]


def _from_curves(fn: Callable[[Dict], Optional[float]]) -> Callable[[Dict], Optional[float]]:
    return lambda metrics: fn(metrics["ap_by_iou"]) if "ap_by_iou" in metrics else None


def _class_mean(values: Sequence[Optional[float]]) -> Optional[float]:
    return None if any(v is None for v in values) else float(np.mean(values))


# name -> value of one evaluation's metrics dict (None when the record lacks what it needs)
ENDPOINTS: Dict[str, Callable[[Dict], Optional[float]]] = {
    "mAP (official: 3D R40, IoU 0.7 / 0.5 / 0.5)": lambda m: m.get("mAP_3d_R40"),
    "Car 3D AP @0.7": lambda m: _official_ap(m, "Car"),
    "Pedestrian 3D AP @0.5": lambda m: _official_ap(m, "Pedestrian"),
    "Cyclist 3D AP @0.5": lambda m: _official_ap(m, "Cyclist"),
    "Car 3D AP @0.5": _from_curves(lambda c: _at(c, "Car", 0.5)),
    "Pedestrian 3D AP @0.25": _from_curves(lambda c: _at(c, "Pedestrian", 0.25)),
    "Cyclist 3D AP @0.25": _from_curves(lambda c: _at(c, "Cyclist", 0.25)),
    "Car 3D AP, mean over IoU 0.5–0.8": _from_curves(lambda c: _mean_over(c, "Car", 0.5, 0.8)),
    "mAP, each class's AP mean over IoU 0.1–0.9": _from_curves(
        lambda c: _class_mean([_mean_over(c, k, 0.1, 0.9) for k in CLASSES])),
    "mAP of Car and Pedestrian (official IoU)": lambda m: _class_mean([_official_ap(m, "Car"),
                                                                       _official_ap(m, "Pedestrian")]),
}


# where a run's Car boxes go wrong (`car_errors`, benchmarks/car_error_breakdown.py): diagnostics read beside the
# endpoints, not candidates for the comparison (lower is better for the errors)
CAR_ERRORS: Dict[str, Callable[[Dict], Optional[float]]] = {
    "Car recall @ IoU 0.5 (%)": lambda m: _car_error(m, "recall_0.5", 100.0),
    "Car recall @ IoU 0.7 (%)": lambda m: _car_error(m, "recall_0.7", 100.0),
    "Car centre error (cm, median of matches)": lambda m: _car_error(m, "centre_err_m", 100.0),
    "Car size error (% of the size, median)": lambda m: _car_error(m, "size_rel_err", 100.0),
    "Car heading error (deg, median)": lambda m: _car_error(m, "heading_err_deg", 1.0),
    "Car boxes facing backwards (%)": lambda m: _car_error(m, "flipped_share", 100.0),
}


def _car_error(metrics: Dict, key: str, scale: float) -> Optional[float]:
    value = metrics.get("car_errors", {}).get(key)
    return None if value is None or value != value else float(value) * scale  # NaN (no matched car): no value


def car_errors(result_pkl: Path, data_root: Path, score_thresh: float = 0.1) -> Dict:
    """`car_error_breakdown.breakdown` of one evaluation's `result.pkl` against the val infos of `data_root`:
    recall at IoU 0.5 / 0.7 and the centre, size and heading errors of the boxes placed on cars."""
    from benchmarks.car_error_breakdown import breakdown
    from pcdet_trail.utils.pickle_io import load_pickle

    det_annos = load_pickle(Path(result_pkl), list)
    infos = load_pickle(Path(data_root) / "kitti_infos_val.pkl", list)
    out = breakdown(det_annos, infos, score_thresh)
    return {k: (round(v, 5) if isinstance(v, float) else v) for k, v in out.items()}


def endpoint_value(record: Dict, weights: str, endpoint: str) -> Optional[float]:
    metrics = record["metrics"].get(weights)
    if metrics is None:
        return None
    return (ENDPOINTS.get(endpoint) or CAR_ERRORS[endpoint])(metrics)


def _rms(p: Optional[Dict]) -> Optional[float]:
    return None if p is None else float(np.sqrt(np.mean(np.square(p["diffs"]))))


def endpoint_table(records: Sequence[Dict], weights: str, ratio: float) -> List[str]:
    """Per endpoint: scratch's spread, the paired differences of the negative control (re-seeded random - scratch:
    inits that must be equal) and, where it ran, of the chaos control (scratch's own backbone nudged by 1e-6), the
    positive control's paired gain, and gain / noise (how many noise stds the gain is). The noise is the root mean
    square of the negative control's differences (their true mean is 0), so one pair already gives it."""
    from benchmarks.campaign import report, stats

    scratch = report.select(records, "scratch", ratio, same_seeds=True)
    chaos = bool(report.select(records, "scratch_jitter", ratio))
    rows = []
    for name in ENDPOINTS:
        def pair(init: str) -> Optional[Dict]:
            same, _ = report.seed_pairs(report.select(records, init, ratio), scratch, weights)
            a = {k: endpoint_value(x, weights, name) for k, (x, _) in same.items()}
            b = {k: endpoint_value(y, weights, name) for k, (_, y) in same.items()}
            keep = [k for k in same if a[k] is not None and b[k] is not None]
            return stats.paired({k: a[k] for k in keep}, {k: b[k] for k in keep})

        def diffs(p: Optional[Dict]) -> str:
            return "n/a" if p is None else " ".join(f"{d:+.1f}" for d in p["diffs"])

        neg, pos, jit = pair("random_reseed"), pair("supervised"), pair("scratch_jitter")
        if neg is None and pos is None:
            continue
        levels = [v for v in (endpoint_value(r, weights, name) for r in scratch) if v is not None]
        noise = _rms(neg)
        gain = None if pos is None else pos["mean"]
        ratio_text = "n/a" if noise is None or gain is None or noise == 0 else f"{gain / noise:+.2f}"
        spread = f" ± {stats.std(levels):.2f}" if len(levels) > 1 else ""
        chaos_cells = f" {diffs(jit)} | {report._fmt(_rms(jit))} |" if chaos else ""
        rows.append(f"| {name} | {report._fmt(stats.mean(levels))}{spread} (n={len(levels)}) | {diffs(neg)} | "
                    f"{report._fmt(noise)} |{chaos_cells} {diffs(pos)} | {report._fmt(gain)} | {ratio_text} |")
    if not rows:
        return []
    chaos_head = (" chaos control − scratch | its rms |", "---|---:|") if chaos else ("", "")
    return [f"Which number separates the controls ({ratio:.0%} labels, {report.WEIGHT_LABELS[weights]}; pairs of one "
            "machine; noise = root mean square of the negative control's paired differences, which should be 0; "
            "endpoints other than the official ones need `ap_by_iou`, i.e. the run's predictions, `posthoc`):", "",
            f"| endpoint | scratch | negative control − scratch | noise |{chaos_head[0]} positive control − scratch | "
            "gain | gain / noise |", f"|---|---:|---|---:|{chaos_head[1]}---|---:|---:|"] + rows + [""]


def null_pool_endpoint_table(records: Sequence[Dict], weights: str, ratio: float, per_init: int = 5,
                             endpoints: Optional[Sequence[str]] = None, title: Optional[str] = None) -> List[str]:
    """The unpaired design per endpoint: the null pool (every run of an init that must equal scratch, on the machine
    of most positive-control runs) as mean ± std, each other init against it (Welch), and what `per_init` runs of
    an init against this pool would resolve (2 SE, if the init spreads like the pool). Under chaos this, not the
    paired table above, is what an endpoint can resolve."""
    from benchmarks.campaign import report, stats
    from benchmarks.campaign.plan import INITS

    positive = [r for r in report.select(records, "supervised", ratio)]
    if not positive:
        return []
    counts: Dict[str, int] = {}
    for r in positive:
        counts[report.machine(r)] = counts.get(report.machine(r), 0) + 1
    where = max(sorted(counts), key=lambda m: counts[m])
    here = [r for r in records if report.machine(r) == where]
    null = [r for init in report.NULL_INITS for r in report.select(here, init, ratio)]
    others = [i for i in INITS if i not in report.NULL_INITS and report.select(here, i, ratio)]
    rows = []
    for name in (ENDPOINTS if endpoints is None else endpoints):
        pool = [v for v in (endpoint_value(r, weights, name) for r in null) if v is not None]
        if len(pool) < 2:
            continue
        cells = []
        for init in others:
            vals = [v for v in (endpoint_value(r, weights, name) for r in report.select(here, init, ratio))
                    if v is not None]
            w = stats.welch(vals, pool)
            cells.append(stats.format_welch(w) if w is not None else
                         (" ".join(f"{v - stats.mean(pool):+.2f}" for v in vals) + f" (n={len(vals)})" if vals else "n/a"))
        spread = stats.std(pool)
        resolves = 2.0 * spread * (1.0 / len(pool) + 1.0 / per_init) ** 0.5
        rows.append(f"| {name} | {stats.mean(pool):.2f} ± {spread:.2f} (n={len(pool)}) | ±{resolves:.2f} | "
                    + " | ".join(cells) + " |")
    if not rows:
        return []
    head = " | ".join(f"{report.LABELS.get(i, i)} − pool" for i in others)
    return [f"{title or 'Each endpoint against the null pool'} ({ratio:.0%} labels, {report.WEIGHT_LABELS[weights]}, "
            f"{where}: scratch, its 1e-6 nudge and re-seeded backbones pooled; unpaired, Welch; \"resolves\" = 2 SE "
            f"of {per_init} runs of one init against this pool):", "",
            f"| endpoint | null pool | resolves | {head} |", "|---|---:|---:|" + "---|" * len(others)] + rows + [""]


def car_error_table(records: Sequence[Dict], weights: str, ratio: float) -> List[str]:
    """Where each init's Car boxes go wrong, against the null pool (`CAR_ERRORS`; runs whose predictions were here
    when they finished or at a `posthoc` pass): a lower Car AP at strict IoU is a centre, size or heading error, or
    cars not found at all."""
    table = null_pool_endpoint_table(records, weights, ratio, endpoints=tuple(CAR_ERRORS),
                                     title="Where the Car boxes go wrong, against the null pool")
    if not table:
        return []
    return table[:1] + ["", "(Each ground-truth Car of the val half matched to its Car prediction of highest 3D IoU with "
                            "score >= 0.1; the errors are medians over the matches at IoU >= 0.5: "
                            "`benchmarks/car_error_breakdown.py`.)"] + table[1:]
