"""The numbers of the campaign's tables: spreads, paired differences with 95 % intervals, power, bootstrap."""
from __future__ import annotations

import math
import pickle
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

CLASSES = ("Car", "Pedestrian", "Cyclist")


def mean(values: Sequence[float]) -> Optional[float]:
    return float(np.mean(values)) if len(values) else None


def std(values: Sequence[float]) -> Optional[float]:
    """Sample standard deviation (ddof 1); None under two values."""
    return float(np.std(values, ddof=1)) if len(values) > 1 else None


def t_quantile(n: int, level: float = 0.95) -> float:
    """Two-sided Student-t quantile for n values (n - 1 degrees of freedom)."""
    from scipy.stats import t

    return float(t.ppf(0.5 + level / 2, n - 1))


def paired(first: Dict[int, float], second: Dict[int, float]) -> Optional[Dict]:
    """first - second over the keys both hold: n, mean, std, SE, the 95 % t interval, how often first is above."""
    keys = sorted(set(first) & set(second))
    if not keys:
        return None
    diffs = [first[k] - second[k] for k in keys]
    out = {"n": len(diffs), "mean": float(np.mean(diffs)), "std": std(diffs), "above": sum(d > 0 for d in diffs),
           "se": None, "ci95": None, "diffs": diffs}
    if len(diffs) > 1:
        out["se"] = out["std"] / math.sqrt(len(diffs))
        half = t_quantile(len(diffs)) * out["se"]
        out["ci95"] = (out["mean"] - half, out["mean"] + half)
    return out


def welch(first: Sequence[float], second: Sequence[float]) -> Optional[Dict]:
    """mean(first) - mean(second) of two independent samples: n's, mean, SE, Welch-Satterthwaite degrees of freedom
    and the 95 % t interval (None under two values in either sample, or with no spread at all)."""
    a, b = np.asarray(first, dtype=np.float64), np.asarray(second, dtype=np.float64)
    if len(a) < 2 or len(b) < 2:
        return None
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    if va + vb == 0:
        return None
    se = math.sqrt(va + vb)
    dof = (va + vb) ** 2 / ((va ** 2 / (len(a) - 1) if va else 0.0) + (vb ** 2 / (len(b) - 1) if vb else 0.0))
    from scipy.stats import t

    half = float(t.ppf(0.975, dof)) * se
    diff = float(a.mean() - b.mean())
    return {"n": (len(a), len(b)), "mean": diff, "se": se, "dof": float(dof), "ci95": (diff - half, diff + half)}


def format_welch(w: Optional[Dict]) -> str:
    if w is None:
        return "n/a"
    lo, hi = w["ci95"]
    return f"{w['mean']:+.2f} ± {w['se']:.2f} SE, 95 % [{lo:+.2f}, {hi:+.2f}] ({w['n'][0]} vs {w['n'][1]} runs)"


def resolvable(paired_std: float, n: int) -> float:
    """The smallest true difference that n paired seeds put 2 standard errors from 0: 2 S / sqrt(n)."""
    return 2.0 * paired_std / math.sqrt(n)


def seeds_needed(paired_std: float, effect: float) -> int:
    """Seeds for `effect` to sit 2 standard errors from 0 at paired std S."""
    return max(2, math.ceil((2.0 * paired_std / effect) ** 2))


def format_paired(p: Optional[Dict]) -> str:
    if p is None:
        return "n/a"
    if p["n"] == 1:
        return f"{p['mean']:+.2f} (n=1)"
    lo, hi = p["ci95"]
    return f"{p['mean']:+.2f} ± {p['se']:.2f} SE, 95 % [{lo:+.2f}, {hi:+.2f}] (n={p['n']}, above in {p['above']})"


# ---------------------------------------------------------------------------------------------------------------
# the val-frame bootstrap: how much of a run's number is the choice of val frames
# ---------------------------------------------------------------------------------------------------------------
def bootstrap_maps(gt_annos: List[dict], dt_annos: List[dict], replicates: int, seed: int = 0,
                   classes: Sequence[str] = CLASSES) -> List[float]:
    """Moderate 3D R40 mAP of `replicates` resamplings (with replacement) of the val frames."""
    return [row[0] for row in bootstrap_map_rows(gt_annos, [dt_annos], replicates, seed, classes)]


def bootstrap_map_rows(gt_annos: List[dict], dt_runs: Sequence[List[dict]], replicates: int, seed: int = 0,
                       classes: Sequence[str] = CLASSES) -> List[List[float]]:
    """Per replicate, the moderate 3D R40 mAP of each run in `dt_runs` on one and the same resampling of the frames
    (so a paired difference sees the frames both runs were scored on)."""
    from pcdet_trail.datasets.kitti.kitti_object_eval_python.eval import get_official_eval_result
    from pcdet_trail.engine.eval_utils import moderate_map

    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(replicates):
        idx = rng.integers(0, len(gt_annos), len(gt_annos))
        gts = [gt_annos[i] for i in idx]
        row = []
        for dt in dt_runs:
            text, _ = get_official_eval_result(gts, [dt[i] for i in idx], list(classes))
            row.append(moderate_map(text, "3d", "R40", list(classes)))
        rows.append(row)
    return rows


def _val_annos(result_pkl: Path, data_root: Path):
    """(gt annos of the val infos, the predictions of `result_pkl` in the same frame order)."""
    with open(result_pkl, "rb") as f:
        det_annos = pickle.load(f)
    with open(Path(data_root) / "kitti_infos_val.pkl", "rb") as f:
        infos = pickle.load(f)
    by_frame = {str(d["frame_id"]): d for d in det_annos}
    frames = [str(info["point_cloud"]["lidar_idx"]) for info in infos]
    missing = [f for f in frames if f not in by_frame]
    if missing:
        raise SystemExit(f"campaign: error: {result_pkl} has no predictions for {len(missing)} val frames "
                         f"(first: {missing[0]}); is it an evaluation of {data_root}?")
    return [info["annos"] for info in infos], [by_frame[f] for f in frames]


def val_bootstrap(result_pkl: Path, data_root: Path, replicates: int) -> Dict:
    """{'replicates', 'std', 'p2.5', 'p97.5'} of the val-frame bootstrap of one evaluation's predictions."""
    gt, dt = _val_annos(result_pkl, data_root)
    maps = bootstrap_maps(gt, dt, replicates)
    return {"replicates": replicates, "std": std(maps), "p2.5": float(np.percentile(maps, 2.5)),
            "p97.5": float(np.percentile(maps, 97.5))}


def paired_val_bootstrap(result_pkl: Path, partner_pkl: Path, data_root: Path, replicates: int) -> Dict:
    """{'replicates', 'std', 'corr'}: the val-frame bootstrap of the difference (this run - its partner), both runs
    scored on the same resampled frames: how much of a paired difference the choice of val frames makes."""
    gt, dt = _val_annos(result_pkl, data_root)
    _, partner = _val_annos(partner_pkl, data_root)
    rows = np.asarray(bootstrap_map_rows(gt, [dt, partner], replicates))
    spread = rows.std(axis=0)
    corr = float(np.corrcoef(rows[:, 0], rows[:, 1])[0, 1]) if replicates > 2 and spread.min() > 0 else None
    return {"replicates": replicates, "std": std(rows[:, 0] - rows[:, 1]), "corr": corr}
