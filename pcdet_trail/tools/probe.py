"""Linear probes of frozen BEV features: how much of what detection needs does a backbone already hold?

The standard way self-supervised work tells a learned representation from a random one (a frozen encoder, a linear
read-out per task). For each initialisation — every `--ckpt` (a TraIL-Det pre-training checkpoint or a fine-tuned
detector, loaded as `--pretrained_model` loads it: non-strict, matching names only) and `--random_inits` random
ones — the detector of `--cfg_file` runs up to `spatial_features_2d` (B, C, H, W) with no gradient, on the
training split (fit) and the val split (score), without augmentation. Every occupied BEV cell (a point falls in it)
is one sample; targets come from the ground-truth boxes:

* per class, "cell centre inside a box of that class" (logistic regression, scored by average precision; the
  share of positive cells is the AP of a read-out that knows nothing);
* at the cells inside a box of `--reg_class` (default the first class): heading (sin θ, cos θ: the direction a
  detector's direction classifier needs), axis (sin 2θ, cos 2θ), log size (dx, dy, dz) and the centre offset
  (box centre − cell centre, x and y); ridge regression, scored by R² on val (mean over the target's columns).

Beside the read-outs, `erank` is the effective rank of the fit split's raw cell features (exp of the entropy of the
normalised eigenvalues of their covariance; C for isotropic features, 1 for features on a line), and `erank_3d` the
same of backbone_3d's BEV map (`spatial_features`, the input of backbone_2d): a pretext that collapses the features
into a few directions shows here, whatever the read-outs still find in them.

Features are standardised with the fit split's mean and std; `--bn frame` (default) runs BatchNorm on each
frame's own statistics, so every initialisation is compared at the same feature scale (`running` uses the
stored running statistics). Output: a table on the console, `probe.json`, `probe.md` and `probe.png` (bars per
metric and initialisation) in `--out`.

    python -m pcdet_trail.tools.probe --cfg_file cfgs/kitti_models/second_tiny.yaml --ckpt pre.pth \
        --data_path data/sim_kitti --out output/probe
"""
from __future__ import annotations

import argparse
import copy
import json
import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from pcdet_trail.utils.errors import UsageError

REGRESSION_TARGETS = ("heading", "axis", "size", "offset")


# ------------------------------------------------------------------------------------------------ targets
def bev_cell_centres(point_cloud_range: Sequence[float], height: int, width: int) -> np.ndarray:
    """(H * W, 2) x, y of the BEV cell centres, row-major over (H = y, W = x) as `spatial_features_2d`."""
    x0, y0, x1, y1 = float(point_cloud_range[0]), float(point_cloud_range[1]), float(point_cloud_range[3]), \
        float(point_cloud_range[4])
    xs = x0 + (np.arange(width) + 0.5) * (x1 - x0) / width
    ys = y0 + (np.arange(height) + 0.5) * (y1 - y0) / height
    grid_x, grid_y = np.meshgrid(xs, ys)  # (H, W)
    return np.stack([grid_x.ravel(), grid_y.ravel()], axis=1)


def occupied_cells(points_xy: np.ndarray, point_cloud_range: Sequence[float], height: int,
                   width: int) -> np.ndarray:
    """(H * W,) bool: at least one point falls in the cell."""
    x0, y0 = float(point_cloud_range[0]), float(point_cloud_range[1])
    cell_x = (float(point_cloud_range[3]) - x0) / width
    cell_y = (float(point_cloud_range[4]) - y0) / height
    col = np.floor((points_xy[:, 0] - x0) / cell_x).astype(np.int64)
    row = np.floor((points_xy[:, 1] - y0) / cell_y).astype(np.int64)
    keep = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    occupied = np.zeros(height * width, dtype=bool)
    occupied[row[keep] * width + col[keep]] = True
    return occupied


def box_of_cell(cells_xy: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(M,) index of the first box (N, 7+) whose BEV rectangle holds the cell centre (M, 2), -1 for none."""
    owner = np.full(len(cells_xy), -1, dtype=np.int64)
    for i in range(len(boxes) - 1, -1, -1):  # reverse, so the first box wins where boxes overlap
        x, y, _, dx, dy, _, heading = boxes[i, :7]
        rel = cells_xy - np.array([x, y])
        cos_h, sin_h = np.cos(heading), np.sin(heading)
        local_x = rel[:, 0] * cos_h + rel[:, 1] * sin_h
        local_y = -rel[:, 0] * sin_h + rel[:, 1] * cos_h
        owner[(np.abs(local_x) <= dx / 2) & (np.abs(local_y) <= dy / 2)] = i
    return owner


def cell_targets(cells_xy: np.ndarray, boxes: np.ndarray, labels: np.ndarray,
                 num_classes: int) -> Dict[str, np.ndarray]:
    """Per cell (M of them): 'fg' (M, num_classes) bool, 'label' (M,) 1-based class of its box (0: none) and the
    regression targets of its box: 'heading' (M, 2) sin/cos θ, 'axis' (M, 2) sin/cos 2θ, 'size' (M, 3) log dx, dy,
    dz, 'offset' (M, 2) box centre − cell centre (zeros where 'label' is 0)."""
    owner = box_of_cell(cells_xy, boxes) if len(boxes) else np.full(len(cells_xy), -1, dtype=np.int64)
    inside = owner >= 0
    label = np.zeros(len(cells_xy), dtype=np.int64)
    label[inside] = labels[owner[inside]]
    fg = label[:, None] == np.arange(1, num_classes + 1)[None, :]
    box = np.zeros((len(cells_xy), 7))
    box[inside] = boxes[owner[inside], :7]
    heading = box[:, 6]
    return {"fg": fg, "label": label,
            "heading": np.stack([np.sin(heading), np.cos(heading)], axis=1),
            "axis": np.stack([np.sin(2 * heading), np.cos(2 * heading)], axis=1),
            "size": np.log(np.maximum(box[:, 3:6], 1e-3)) * inside[:, None],
            "offset": (box[:, 0:2] - cells_xy) * inside[:, None]}


@dataclass
class ProbeSet:
    """Samples of one split: features (M, C) of occupied cells and their targets (`cell_targets`)."""

    features: np.ndarray
    targets: Dict[str, np.ndarray] = field(default_factory=dict)
    features_3d: Optional[np.ndarray] = None  # (M', C') occupied cells of `spatial_features` (backbone_3d's BEV)

    @classmethod
    def concat(cls, parts: List["ProbeSet"]) -> "ProbeSet":
        if not parts:
            raise UsageError("probe: no frames to probe (an empty split?)")
        has_3d = all(p.features_3d is not None for p in parts)
        return cls(np.concatenate([p.features for p in parts]),
                   {k: np.concatenate([p.targets[k] for p in parts]) for k in parts[0].targets},
                   np.concatenate([p.features_3d for p in parts]) if has_3d else None)


# ------------------------------------------------------------------------------------------------ read-outs
def _standardise(fit: np.ndarray, score: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    mean, std = fit.mean(axis=0), fit.std(axis=0)
    std = np.where(std > 1e-8, std, 1.0)  # dead channels stay zero instead of dividing by zero
    return (fit - mean) / std, (score - mean) / std


def probe_scores(fit: ProbeSet, score: ProbeSet, class_names: Sequence[str], reg_class: int = 1,
                 max_iter: int = 300, ridge_alphas: Sequence[float] = (1.0, 10.0, 100.0, 1e3, 1e4)) -> Dict[str, float]:
    """Linear read-outs fitted on `fit`, scored on `score`: '<class>_ap' (average precision of a logistic
    regression "inside a box of the class"), '<class>_base' (its share of positive cells) and '<target>_r2' (ridge
    regression R² at the cells of class `reg_class`, 1-based). A score without positives in either split is NaN."""
    from sklearn.linear_model import LogisticRegression, RidgeCV
    from sklearn.metrics import average_precision_score, r2_score

    x_fit, x_score = _standardise(fit.features.astype(np.float64), score.features.astype(np.float64))
    out: Dict[str, float] = {}
    for c, name in enumerate(class_names):
        y_fit, y_score = fit.targets["fg"][:, c], score.targets["fg"][:, c]
        out[f"{name}_base"] = float(y_score.mean()) if len(y_score) else float("nan")
        if y_fit.sum() == 0 or y_fit.all() or y_score.sum() == 0:
            out[f"{name}_ap"] = float("nan")
            continue
        clf = LogisticRegression(max_iter=max_iter, C=1.0)
        clf.fit(x_fit, y_fit)
        out[f"{name}_ap"] = float(average_precision_score(y_score, clf.decision_function(x_score)))
    at_fit = fit.targets["label"] == reg_class
    at_score = score.targets["label"] == reg_class
    for target in REGRESSION_TARGETS:
        if at_fit.sum() < 2 or at_score.sum() < 2:
            out[f"{target}_r2"] = float("nan")
            continue
        reg = RidgeCV(alphas=ridge_alphas).fit(x_fit[at_fit], fit.targets[target][at_fit])
        out[f"{target}_r2"] = float(r2_score(score.targets[target][at_score], reg.predict(x_score[at_score])))
    return out


def effective_rank(features: np.ndarray) -> float:
    """exp(entropy) of the normalised eigenvalues of the covariance of `features` (M, C): between 1 and C."""
    x = features.astype(np.float64)
    x = x - x.mean(axis=0)
    eig = np.clip(np.linalg.eigvalsh(x.T @ x / max(len(x), 1)), 0.0, None)
    if eig.sum() <= 0:
        return float("nan")
    share = eig[eig > 0] / eig.sum()
    return float(np.exp(-(share * np.log(share)).sum()))


# ------------------------------------------------------------------------------------------------ features
def _split_cfg(data_cfg, split: str):
    """A copy of DATA_CONFIG whose test mode reads `split`'s frames and infos (no augmentation, labels kept)."""
    out = copy.deepcopy(data_cfg)
    if "DATA_SPLIT" in out:
        out.DATA_SPLIT["test"] = out.DATA_SPLIT[split]
    if "INFO_PATH" in out:
        out.INFO_PATH["test"] = out.INFO_PATH[split]
    out.LABEL_RATIO = None
    return out


def build_model(cfg, dataset, ckpt: Optional[str], seed: int, logger: logging.Logger) -> torch.nn.Module:
    """The detector of `cfg`, initialised with torch seed `seed`, then `ckpt` loaded non-strictly if given."""
    from pcdet_trail.models import build_network

    torch.manual_seed(seed)
    model = build_network(model_cfg=cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset)
    if ckpt is not None:
        model.load_params_from_file(filename=ckpt, logger=logger, to_cpu=True)
    return model


@torch.no_grad()
def bev_features(model: torch.nn.Module, batch_dict: dict, bn: str) -> torch.Tensor:
    """`spatial_features_2d` (B, C, H, W) of the modules before the dense head, BatchNorm per `bn` (the batch
    dict keeps what the modules before wrote, `spatial_features` among them)."""
    model.train(bn == "frame")
    for module in model.module_list:
        if "spatial_features_2d" in batch_dict:
            break
        batch_dict = module(batch_dict)
    if "spatial_features_2d" not in batch_dict:
        raise UsageError("probe: the detector's modules give no 'spatial_features_2d' (a BEV chain is needed: "
                         "SECOND, PV-RCNN, CenterPoint)")
    return batch_dict["spatial_features_2d"]


def collect(model: torch.nn.Module, dataset, bn: str, max_frames: Optional[int],
            reference: Optional[Dict[int, dict]] = None) -> ProbeSet:
    """Features and targets of the occupied cells of the dataset's frames (one frame per forward)."""
    from pcdet_trail.models import load_data_to_device

    parts = []
    count = len(dataset) if max_frames is None else min(max_frames, len(dataset))
    num_classes = len(dataset.class_names)
    for i in range(count):
        sample = reference[i] if reference is not None else dataset[i]
        batch = load_data_to_device(dataset.collate_batch([copy.deepcopy(sample)]), "cpu")
        feats = bev_features(model, batch, bn)[0]  # (C, H, W)
        channels, height, width = feats.shape
        cells = bev_cell_centres(dataset.point_cloud_range, height, width)
        occupied = occupied_cells(sample["points"][:, :2], dataset.point_cloud_range, height, width)
        gt = sample.get("gt_boxes", np.zeros((0, 8), dtype=np.float32))
        targets = cell_targets(cells[occupied], gt[:, :7], gt[:, 7].astype(np.int64), num_classes)
        parts.append(ProbeSet(feats.reshape(channels, -1).t().numpy()[occupied], targets,
                              _occupied_3d(batch.get("spatial_features"), sample, dataset.point_cloud_range)))
    return ProbeSet.concat(parts)


def _occupied_3d(spatial: Optional[torch.Tensor], sample: dict, point_cloud_range) -> Optional[np.ndarray]:
    """(M', C') backbone_3d's BEV map (`spatial_features`, (1, C', H', W')) at its occupied cells, or None."""
    if spatial is None or spatial.dim() != 4:
        return None
    channels, height, width = spatial.shape[1:]
    occupied = occupied_cells(sample["points"][:, :2], point_cloud_range, height, width)
    return spatial[0].reshape(channels, -1).t().float().numpy()[occupied]


# ------------------------------------------------------------------------------------------------ report
def format_table(results: Dict[str, Dict[str, float]], class_names: Sequence[str], reg_name: str) -> str:
    cols = [f"{c} AP" for c in class_names] + [f"{t} R² ({reg_name})" for t in REGRESSION_TARGETS]
    keys = [f"{c}_ap" for c in class_names] + [f"{t}_r2" for t in REGRESSION_TARGETS]
    if any("erank" in scores for scores in results.values()):
        cols, keys = cols + ["effective rank"], keys + ["erank"]
    if any("erank_3d" in scores for scores in results.values()):
        cols, keys = cols + ["effective rank, backbone_3d's BEV"], keys + ["erank_3d"]
    lines = ["| initialisation | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
    for name, scores in results.items():
        lines.append(f"| {name} | " + " | ".join(f"{scores.get(k, float('nan')):.3f}" for k in keys) + " |")
    first = next(iter(results.values()), {})
    lines.append("| (share of positive cells) | " + " | ".join(f"{first.get(f'{c}_base', float('nan')):.3f}"
                                                          for c in class_names) + " |"
                 + " |" * (len(cols) - len(class_names)))
    return "\n".join(lines)


def save_png(path: Path, results: Dict[str, Dict[str, float]], class_names: Sequence[str]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [f"{c}_ap" for c in class_names] + [f"{t}_r2" for t in REGRESSION_TARGETS]
    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 * len(keys) * max(1, len(results)) / 2), 3.6))
    width = 0.8 / max(1, len(results))
    for j, (name, scores) in enumerate(results.items()):
        values = [np.nan_to_num(scores.get(k, np.nan), nan=0.0) for k in keys]
        ax.bar(np.arange(len(keys)) + j * width, values, width, label=name)
    ax.set_xticks(np.arange(len(keys)) + 0.4 - width / 2)
    ax.set_xticklabels([k.replace("_ap", " AP").replace("_r2", " R²") for k in keys], rotation=20)
    ax.set_ylabel("AP (foreground) / R² (regression)")
    ax.set_title("linear probes of frozen BEV features (val split)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path


def _write_text(path: Path, text: str) -> None:
    from pcdet_trail.utils.common_utils import atomic_write_bytes

    atomic_write_bytes(path, text.encode())


# ------------------------------------------------------------------------------------------------ main
def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m pcdet_trail.tools.probe", description=__doc__.splitlines()[0])
    p.add_argument("--cfg_file", required=True, help="the detector cfg (e.g. cfgs/kitti_models/second_tiny.yaml)")
    p.add_argument("--ckpt", nargs="*", default=[], help="checkpoints to probe (pre-training or detector)")
    p.add_argument("--names", nargs="*", default=None, help="a name per --ckpt for the table (default: file names)")
    p.add_argument("--random_inits", type=int, default=2, help="random initialisations probed beside them")
    p.add_argument("--data_path", default=None, help="DATA_CONFIG.DATA_PATH (relative to the current directory)")
    p.add_argument("--fit_split", default="train", help="DATA_SPLIT key fitted on")
    p.add_argument("--score_split", default="test", help="DATA_SPLIT key scored on")
    p.add_argument("--max_frames", type=int, default=None, help="at most this many frames per split")
    p.add_argument("--bn", choices=("frame", "running"), default="frame")
    p.add_argument("--reg_class", default=None, help="class whose cells the regressions use (default: the first)")
    p.add_argument("--out", default="output/probe", help="folder for probe.json / probe.md / probe.png")
    p.add_argument("--set", dest="set_cfgs", nargs=argparse.REMAINDER, default=None, help="cfg overrides, last")
    return p.parse_args(argv)


def run(args: argparse.Namespace) -> Dict[str, Dict[str, float]]:
    from easydict import EasyDict

    from pcdet_trail.config import cfg_from_list, cfg_from_yaml_file
    from pcdet_trail.datasets import build_dataloader
    from pcdet_trail.engine.experiment import require_file

    cfg = cfg_from_yaml_file(args.cfg_file, EasyDict())
    if args.set_cfgs:
        cfg_from_list(args.set_cfgs, cfg)
    if args.data_path:  # a command-line path is the caller's (cfg DATA_PATHs are relative to scripts/, OpenPCDet's tools/)
        cfg.DATA_CONFIG.DATA_PATH = str(Path(args.data_path).resolve())
    for ckpt in args.ckpt:
        require_file(ckpt, "--ckpt")
    names = args.names or [Path(c).stem if Path(c).stem != "latest_model" else Path(c).parent.parent.name
                           for c in args.ckpt]
    if len(names) != len(args.ckpt):
        raise UsageError(f"--names: expected one name per --ckpt ({len(args.ckpt)}), got {len(names)}")
    reg_name = args.reg_class or cfg.CLASS_NAMES[0]
    if reg_name not in cfg.CLASS_NAMES:
        raise UsageError(f"--reg_class: {reg_name!r} is not one of CLASS_NAMES {list(cfg.CLASS_NAMES)}")
    logger = logging.getLogger("pcdet_trail.probe")
    sets = {}
    for split in (args.fit_split, args.score_split):
        dataset, _, _ = build_dataloader(_split_cfg(cfg.DATA_CONFIG, split), cfg.CLASS_NAMES, batch_size=1,
                                         dist=False, workers=0, training=False, logger=logger)
        count = len(dataset) if args.max_frames is None else min(args.max_frames, len(dataset))
        sets[split] = (dataset, {i: dataset[i] for i in range(count)})
    inits = [(name, ckpt, 0) for name, ckpt in zip(names, args.ckpt)]
    inits += [(f"random init, seed {s}", None, s) for s in range(args.random_inits)]
    results: Dict[str, Dict[str, float]] = {}
    for name, ckpt, seed in inits:
        model = build_model(cfg, sets[args.fit_split][0], ckpt, seed, logger)
        fit, score = (collect(model, sets[s][0], args.bn, args.max_frames, sets[s][1])
                      for s in (args.fit_split, args.score_split))
        results[name] = probe_scores(fit, score, cfg.CLASS_NAMES, cfg.CLASS_NAMES.index(reg_name) + 1)
        results[name]["erank"] = effective_rank(fit.features)
        if fit.features_3d is not None:
            results[name]["erank_3d"] = effective_rank(fit.features_3d)
        print(f"[probe] {name}: " + ", ".join(f"{k} {v:.3f}" for k, v in results[name].items()
                                              if not k.endswith("_base")), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = format_table(results, cfg.CLASS_NAMES, reg_name)
    print(table, flush=True)
    _write_text(out / "probe.json", json.dumps({"cfg_file": args.cfg_file, "ckpt": args.ckpt, "bn": args.bn,
                                                "results": results}, indent=2))
    _write_text(out / "probe.md", table + "\n")
    save_png(out / "probe.png", results, cfg.CLASS_NAMES)
    print(f"[probe] wrote {out / 'probe.md'}, {out / 'probe.json'}, {out / 'probe.png'}", flush=True)
    return results


def main(argv: Optional[Sequence[str]] = None) -> int:
    from pcdet_trail.engine.cli import run_guarded

    args = parse_args(argv)
    return run_guarded(lambda: run(args), "probe")


if __name__ == "__main__":
    sys.exit(main())
