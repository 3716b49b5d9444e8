"""PNG figures with matplotlib's Agg backend: bird's-eye views of predictions against ground truth, and the
training loss curve read back from the TensorBoard event files.

CLI (used by scripts/quickstart.sh after training):
  python -m pcdet_trail.engine.visualization --cfg_file CFG --result_pkl .../result.pkl \
      --tb_dir .../tensorboard --out_dir .../vis [--num_frames 4] [--score_thresh 0.3] [--set KEY VALUE ...]
"""
from __future__ import annotations

import argparse
import pickle
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pcdet_trail.utils.box_utils import boxes_to_corners_3d  # noqa: E402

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
        raise ValueError(f"no scalars for {', '.join(tags)} in the event files (known: {', '.join(sorted(scalars))})")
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
    result_pkl = Path(args.result_pkl)
    if not result_pkl.is_file():
        raise FileNotFoundError(f"--result_pkl {result_pkl}: no such file")
    with open(result_pkl, "rb") as f:
        det_annos = pickle.load(f)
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
