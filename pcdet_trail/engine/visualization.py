"""PNG figures with matplotlib's Agg backend: bird's-eye views of predictions against ground truth (one model,
or several side by side: `save_bev_comparison`), the training loss curve read back from the scalar logs, and AP
bars of several models (`save_ap_bars`).

CLI (used by scripts/quickstart.sh after training):
  python -m pcdet_trail.engine.visualization --cfg_file CFG --result_pkl .../result.pkl \
      --tb_dir .../tensorboard --out_dir .../vis [--num_frames 4] [--score_thresh 0.3] [--set KEY VALUE ...]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pcdet_trail.utils.box_utils import boxes_to_corners_3d  # noqa: E402
from pcdet_trail.utils.errors import DatasetError  # noqa: E402
from pcdet_trail.utils.pickle_io import load_pickle  # noqa: E402

PathLike = Union[str, Path]
CLASS_COLORS = ("tab:red", "tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:pink")


def bev_corners(boxes: np.ndarray) -> np.ndarray:
    """(N, 7+) boxes -> (N, 4, 2) bottom-face corners in x, y."""
    boxes = np.asarray(boxes, dtype=np.float32)
    if boxes.size == 0:
        return np.zeros((0, 4, 2), dtype=np.float32)
    boxes = boxes.reshape(-1, boxes.shape[-1])
    return np.asarray(boxes_to_corners_3d(boxes[:, :7]))[:, :4, :2]


def _draw_boxes(ax, boxes: np.ndarray, color, linestyle: str, label: Optional[str], heading: bool = True) -> None:
    corners = bev_corners(boxes)
    for i, quad in enumerate(corners):
        closed = np.concatenate([quad, quad[:1]], axis=0)
        ax.plot(closed[:, 0], closed[:, 1], color=color, linestyle=linestyle, linewidth=1.0,
                label=label if i == 0 else None)
        if heading:  # a tick from the centre to the front face (corners 0 and 1 are the +x face)
            center, front = quad.mean(axis=0), quad[:2].mean(axis=0)
            ax.plot([center[0], front[0]], [center[1], front[1]], color=color, linewidth=1.0)


def draw_bev(ax, points: Optional[np.ndarray] = None, gt_boxes: Optional[np.ndarray] = None,
             pred_boxes: Optional[np.ndarray] = None, pred_labels: Optional[Sequence[int]] = None,
             class_names: Optional[Sequence[str]] = None, pc_range: Optional[Sequence[float]] = None,
             max_points: int = 60000) -> None:
    """Points (grey), GT boxes (green, dashed), predictions (coloured by class) on one axis, x forward."""
    if points is not None and len(points):
        pts = np.asarray(points)
        if len(pts) > max_points:
            pts = pts[np.linspace(0, len(pts) - 1, max_points).astype(np.int64)]
        ax.scatter(pts[:, 0], pts[:, 1], s=0.6, c="0.35", marker=".", linewidths=0)
    if gt_boxes is not None and len(gt_boxes):
        _draw_boxes(ax, np.asarray(gt_boxes), "tab:green", "--", "ground truth")
    if pred_boxes is not None and len(pred_boxes):
        labels = np.asarray(pred_labels if pred_labels is not None else np.ones(len(pred_boxes)), dtype=np.int64)
        for label in np.unique(labels):
            name = class_names[label - 1] if class_names is not None and 0 < label <= len(class_names) else str(label)
            _draw_boxes(ax, np.asarray(pred_boxes)[labels == label], CLASS_COLORS[(label - 1) % len(CLASS_COLORS)],
                        "-", f"pred {name}")
    if pc_range is not None:
        ax.set_xlim(pc_range[0], pc_range[3])
        ax.set_ylim(pc_range[1], pc_range[4])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def save_bev_png(path: PathLike, points: Optional[np.ndarray] = None, gt_boxes: Optional[np.ndarray] = None,
                 pred_boxes: Optional[np.ndarray] = None, pred_labels: Optional[Sequence[int]] = None,
                 class_names: Optional[Sequence[str]] = None, pc_range: Optional[Sequence[float]] = None,
                 title: Optional[str] = None) -> Path:
    """One bird's-eye-view PNG; returns its path."""
    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    try:
        draw_bev(ax, points, gt_boxes, pred_boxes, pred_labels, class_names, pc_range)
        if title:
            ax.set_title(title)
        handles, labels = ax.get_legend_handles_labels()
        if handles:
            ax.legend(loc="upper right", fontsize=8)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, bbox_inches="tight")
    finally:
        plt.close(fig)
    return path


def _smooth(values: np.ndarray, window: int) -> np.ndarray:
    if window <= 1 or len(values) < window:
        return values
    kernel = np.ones(window) / window
    return np.convolve(values, kernel, mode="valid")


def save_loss_curve(path: PathLike, scalars: Dict[str, List[Tuple[int, float]]],
                    tags: Sequence[str] = ("train/loss",), title: str = "training loss") -> Path:
    """Loss against iteration (raw and moving average) for each tag present; returns the PNG path."""
    present = [t for t in tags if scalars.get(t)]
    if not present:
        raise DatasetError(f"no scalars for {', '.join(tags)} in the scalar log (known: {', '.join(sorted(scalars))})")
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    try:
        for tag in present:
            steps, values = (np.asarray(v) for v in zip(*sorted(scalars[tag])))
            line, = ax.plot(steps, values, alpha=0.35, linewidth=0.8)
            window = max(len(values) // 20, 1)
            ax.plot(steps[window - 1:], _smooth(values, window), color=line.get_color(), label=tag)
        ax.set_xlabel("iteration")
        ax.set_ylabel("loss")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, bbox_inches="tight")
    finally:
        plt.close(fig)
    return path


def save_prediction_frames(dataset, det_annos: Sequence[dict], out_dir: PathLike, num_frames: int = 4,
                           score_thresh: float = 0.3) -> List[Path]:
    """BEV PNGs of the first `num_frames` frames: the dataset's points and GT boxes against the predictions
    of `det_annos` scoring at least `score_thresh`."""
    by_frame = {str(anno.get("frame_id")): anno for anno in det_annos}
    names = list(dataset.class_names)
    paths = []
    for index in range(min(num_frames, len(dataset))):
        sample = dataset[index]
        if sample is None:
            continue
        frame_id = str(sample.get("frame_id", index))
        anno = by_frame.get(frame_id, {})
        keep = np.asarray(anno.get("score", np.zeros(0))) >= score_thresh
        pred_boxes = np.asarray(anno.get("boxes_lidar", np.zeros((0, 7))))[keep]
        pred_labels = [names.index(n) + 1 if n in names else 0 for n in np.asarray(anno.get("name", []))[keep]]
        gt = sample.get("gt_boxes")
        paths.append(save_bev_png(Path(out_dir) / f"bev_{frame_id}.png", points=sample.get("points"),
                                  gt_boxes=None if gt is None else gt[:, :7], pred_boxes=pred_boxes,
                                  pred_labels=pred_labels, class_names=names,
                                  pc_range=getattr(dataset, "point_cloud_range", None),
                                  title=f"frame {frame_id}: {len(pred_boxes)} predictions with score >= "
                                        f"{score_thresh:g} (of {len(keep)}), {0 if gt is None else len(gt)} "
                                        f"ground-truth boxes"))
    return paths


def save_ap_bars(path: PathLike, ap_by_model: Dict[str, Dict[Tuple[str, str], float]],
                 classes: Sequence[str], difficulties: Sequence[str] = ("easy", "moderate", "hard"),
                 title: str = "3D AP (R40)") -> Path:
    """Grouped bars: one group per (class, difficulty), one bar per model; `ap_by_model[model][(cls, diff)]`
    is an AP in percent (missing entries are drawn as 0 and marked n/a). Returns the PNG path."""
    if not ap_by_model:
        raise ValueError("save_ap_bars: no model results to draw")
    groups = [(c, d) for c in classes for d in difficulties]
    models = list(ap_by_model)
    width = 0.8 / len(models)
    fig, ax = plt.subplots(figsize=(max(8.0, 0.8 * len(groups)), 4.5), dpi=110)
    try:
        x = np.arange(len(groups))
        for m, model in enumerate(models):
            values = [ap_by_model[model].get(g) for g in groups]
            heights = [0.0 if v is None or not np.isfinite(v) else v for v in values]
            bars = ax.bar(x + (m - (len(models) - 1) / 2) * width, heights, width, label=model)
            for bar, v in zip(bars, values):
                ax.text(bar.get_x() + bar.get_width() / 2, bar.get_height() + 0.5,
                        "n/a" if v is None or not np.isfinite(v) else f"{v:.1f}", ha="center", va="bottom",
                        fontsize=7, rotation=90)
        ax.set_xticks(x)
        ax.set_xticklabels([f"{c}\n{d}" for c, d in groups], fontsize=8)
        ax.set_ylabel("AP (%)")
        ax.set_ylim(0, max(10.0, 1.25 * max([0.0] + [v for r in ap_by_model.values() for v in r.values()
                                                     if v is not None and np.isfinite(v)])))
        ax.set_title(title)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=8)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, bbox_inches="tight")
    finally:
        plt.close(fig)
    return path


def save_bev_comparison(path: PathLike, points: Optional[np.ndarray], gt_boxes: Optional[np.ndarray],
                        preds: Dict[str, Tuple[np.ndarray, Sequence[int]]], class_names: Sequence[str],
                        pc_range: Optional[Sequence[float]] = None, title: Optional[str] = None) -> Path:
    """Side-by-side bird's-eye views of one frame, one panel per model: the same points and ground truth
    against `preds[model] = (boxes (M, 7), labels (M,))`. Returns the PNG path."""
    if not preds:
        raise ValueError("save_bev_comparison: no model predictions to draw")
    fig, axes = plt.subplots(1, len(preds), figsize=(6.5 * len(preds), 6.5), dpi=100, squeeze=False)
    try:
        for ax, (model, (boxes, labels)) in zip(axes[0], preds.items()):
            draw_bev(ax, points, gt_boxes, boxes, labels, class_names, pc_range)
            ax.set_title(f"{model}: {len(boxes)} predictions")
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc="upper right", fontsize=7)
        if title:
            fig.suptitle(title)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, bbox_inches="tight")
    finally:
        plt.close(fig)
    return path


def _kept_predictions(anno: dict, names: Sequence[str], score_thresh: float) -> Tuple[np.ndarray, List[int]]:
    keep = np.asarray(anno.get("score", np.zeros(0))) >= score_thresh
    boxes = np.asarray(anno.get("boxes_lidar", np.zeros((0, 7)))).reshape(-1, 7)[keep]
    labels = [list(names).index(n) + 1 if n in names else 0 for n in np.asarray(anno.get("name", []))[keep]]
    return boxes, labels


def save_comparison_frames(dataset, annos_by_model: Dict[str, Sequence[dict]], out_dir: PathLike,
                           num_frames: int = 4, score_thresh: float = 0.3) -> List[Path]:
    """`bev_compare_<frame>.png` for the first `num_frames` frames: each model's predictions (result.pkl
    annos, matched by frame_id) scoring at least `score_thresh` against the dataset's ground truth."""
    names = list(dataset.class_names)
    by_model = {m: {str(a.get("frame_id")): a for a in annos} for m, annos in annos_by_model.items()}
    paths = []
    for index in range(min(num_frames, len(dataset))):
        sample = dataset[index]
        if sample is None:
            continue
        frame_id = str(sample.get("frame_id", index))
        gt = sample.get("gt_boxes")
        preds = {m: _kept_predictions(annos.get(frame_id, {}), names, score_thresh) for m, annos in by_model.items()}
        paths.append(save_bev_comparison(
            Path(out_dir) / f"bev_compare_{frame_id}.png", sample.get("points"),
            None if gt is None else gt[:, :7], preds, names, getattr(dataset, "point_cloud_range", None),
            title=f"frame {frame_id}: predictions with score >= {score_thresh:g} against "
                  f"{0 if gt is None else len(gt)} ground-truth boxes (green, dashed)"))
    return paths


def _parse_args(argv: Optional[Sequence[str]]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description="BEV PNGs of predictions vs ground truth, and the loss curve")
    parser.add_argument("--cfg_file", type=str, required=True)
    parser.add_argument("--result_pkl", type=str, required=True, help="result.pkl written by the evaluation")
    parser.add_argument("--tb_dir", type=str, default=None, help="tensorboard/ folder of the training run")
    parser.add_argument("--out_dir", type=str, required=True)
    parser.add_argument("--num_frames", type=int, default=4)
    parser.add_argument("--score_thresh", type=float, default=0.3, help="predictions drawn above this score")
    parser.add_argument("--set", dest="set_cfgs", default=None, nargs=argparse.REMAINDER)
    return parser.parse_args(argv)


def main(argv: Optional[Sequence[str]] = None) -> List[Path]:
    from pcdet_trail.engine.cli import import_plugins, load_cfg, reset_global_cfg
    from pcdet_trail.engine.tb_logger import read_scalars

    args = _parse_args(argv)
    import_plugins()
    cfg = load_cfg(args.cfg_file, args.set_cfgs, reset_global_cfg())
    det_annos = load_pickle(args.result_pkl, list, what="--result_pkl")
    from pcdet_trail.datasets import build_dataloader

    dataset, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False, workers=0,
                                     training=False)
    paths = save_prediction_frames(dataset, det_annos, args.out_dir, args.num_frames, args.score_thresh)
    if args.tb_dir is not None:
        paths.append(save_loss_curve(Path(args.out_dir) / "loss_curve.png", read_scalars(args.tb_dir)))
    for path in paths:
        print(f"saved {path}")
    return paths


if __name__ == "__main__":
    from pcdet_trail.engine.cli import run_guarded

    sys.exit(run_guarded(lambda: main(), "visualization"))
