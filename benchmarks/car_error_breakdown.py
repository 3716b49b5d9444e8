"""Where a detector's Car AP goes: recall at 3D IoU 0.5 vs 0.7, and the heading, size and centre errors of the
boxes it places on cars — for several fine-tuning runs side by side (e.g. scratch vs pre-trained, same seed).

For each run folder, the newest `result.pkl` under it (what `scripts/train.py` / `scripts/test.py` write after
evaluation: OpenPCDet's det annos, with `boxes_lidar`) is matched frame by frame against the ground truth of the
KITTI-format val infos (`--infos`, default `<data>/kitti_infos_val.pkl`). Every ground-truth Car (DontCare and
other classes left out) is matched to the Car prediction of highest 3D IoU with score >= `--score_thresh`:

* recall@0.5 / recall@0.7: the share of ground-truth Cars with a match at that 3D IoU;
* at the matches with IoU >= 0.5 (the boxes on cars): median centre error (m, BEV), median |Δ size| / size (mean
  of dx, dy, dz), median heading error (deg, in [0, 180]), and the share of matches whose heading is off by more
  than 90° (a front / back confusion: the direction classifier's error, which 3D IoU does not see and AOS does).

    python benchmarks/car_error_breakdown.py --data /work/le/kitti --runs RUN_DIR [RUN_DIR ...] [--names ...]

Prints a markdown table and writes `--out` (json) when given.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pcdet_trail.ops.iou3d_nms.iou3d_nms_utils import boxes_iou3d_gpu  # noqa: E402


def newest_result(run_dir: Path) -> Path:
    found = sorted(Path(run_dir).rglob("result.pkl"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise SystemExit(f"car_error_breakdown: error: no result.pkl under {run_dir}")
    return found[-1]


def heading_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| wrapped to [0, π] (radians)."""
    diff = np.abs((a - b + np.pi) % (2 * np.pi) - np.pi)
    return diff


def match_cars(gt: np.ndarray, pred: np.ndarray) -> tuple:
    """gt (G, 7), pred (P, 7) -> (best IoU (G,), index of the best prediction (G,), -1 without any)."""
    if len(gt) == 0 or len(pred) == 0:
        return np.zeros(len(gt)), np.full(len(gt), -1)
    import torch

    iou = boxes_iou3d_gpu(torch.as_tensor(gt, dtype=torch.float32), torch.as_tensor(pred, dtype=torch.float32))
    iou = iou.numpy() if hasattr(iou, "numpy") else np.asarray(iou)
    return iou.max(axis=1), iou.argmax(axis=1)


def breakdown(det_annos: List[dict], gt_infos: List[dict], score_thresh: float = 0.1,
              class_name: str = "Car") -> Dict[str, float]:
    """The figures of the module docstring for one run."""
    dets = {str(a["frame_id"]): a for a in det_annos}
    ious, centre, size, heading = [], [], [], []
    for info in gt_infos:
        annos = info["annos"]
        keep = annos["name"] == class_name
        gt = np.asarray(annos["gt_boxes_lidar"])[keep[: len(annos["gt_boxes_lidar"])]]
        det = dets.get(str(info["point_cloud"]["lidar_idx"]))
        pred = np.zeros((0, 7))
        if det is not None and len(det["name"]):
            sel = (np.asarray(det["name"]) == class_name) & (np.asarray(det["score"]) >= score_thresh)
            pred = np.asarray(det["boxes_lidar"])[sel][:, :7]
        best, idx = match_cars(gt[:, :7], pred)
        ious.append(best)
        on_car = best >= 0.5
        if on_car.any():
            g, p = gt[on_car], pred[idx[on_car]]
            centre.append(np.linalg.norm(g[:, :2] - p[:, :2], axis=1))
            size.append(np.mean(np.abs(g[:, 3:6] - p[:, 3:6]) / g[:, 3:6], axis=1))
            heading.append(heading_error(g[:, 6], p[:, 6]))
    ious = np.concatenate(ious) if ious else np.zeros(0)
    cat = (lambda parts: np.concatenate(parts) if parts else np.zeros(0))
    centre, size, heading = cat(centre), cat(size), cat(heading)
    med = (lambda x: float(np.median(x)) if len(x) else float("nan"))
    return {"gt_cars": int(len(ious)), "recall_0.5": float((ious >= 0.5).mean()) if len(ious) else float("nan"),
            "recall_0.7": float((ious >= 0.7).mean()) if len(ious) else float("nan"),
            "matched": int(len(heading)), "centre_err_m": med(centre), "size_rel_err": med(size),
            "heading_err_deg": med(np.degrees(heading)),
            "flipped_share": float((heading > np.pi / 2).mean()) if len(heading) else float("nan")}


def format_table(rows: Dict[str, Dict[str, float]]) -> str:
    cols = ["recall_0.5", "recall_0.7", "matched", "centre_err_m", "size_rel_err", "heading_err_deg", "flipped_share"]
    lines = ["| run | GT cars | " + " | ".join(cols) + " |", "|---|---:|" + "---:|" * len(cols)]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['gt_cars']} | " + " | ".join(
            f"{r[c]:.3f}" if isinstance(r[c], float) else str(r[c]) for c in cols) + " |")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="KITTI-format data root (for kitti_infos_val.pkl)")
    p.add_argument("--infos", default=None, help="ground-truth infos (default <data>/kitti_infos_val.pkl)")
    p.add_argument("--runs", nargs="+", required=True, help="run folders holding a result.pkl")
    p.add_argument("--names", nargs="*", default=None)
    p.add_argument("--score_thresh", type=float, default=0.1)
    p.add_argument("--out", default=None, help="json file for the figures")
    args = p.parse_args(argv)
    from pcdet_trail.utils.pickle_io import load_pickle

    infos = load_pickle(Path(args.infos or Path(args.data) / "kitti_infos_val.pkl"), list)
    names = args.names or [Path(r).name for r in args.runs]
    rows = {}
    for name, run in zip(names, args.runs):
        det_annos = load_pickle(newest_result(Path(run)), list)
        rows[name] = breakdown(det_annos, infos, args.score_thresh)
    print(format_table(rows))
    if args.out:
        from pcdet_trail.utils.common_utils import atomic_write_bytes

        atomic_write_bytes(args.out, json.dumps(rows, indent=2).encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
