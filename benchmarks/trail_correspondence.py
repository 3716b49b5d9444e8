"""Does the TraIL of a proposal find its partner in the other view, before any training?

The descriptor can only help the pretext if the two views' TraIL of the same proposal are closer to each other than
to the other proposals' TraIL. This measures it directly on the pre-training batches of a cfg, for a grid of view
settings × descriptor settings, with no network weights involved: the raw partner match (% of view-1 proposals whose
nearest view-2 TraIL, Euclidean over the resized matrix, is their partner; chance = 100 / NUM_PROPOSALS).

What the views do to a ball, and the descriptor key that undoes it:

    per-view scale      the ball holds other points, its distances scale   DESCRIPTOR.BALL_SCALE scene
    per-view dropout /  each view drops other points of the ball           DESCRIPTOR.POINT_SET shared
    MAX_POINTS / range

    python benchmarks/trail_correspondence.py [--views shipped paper ...] [--descriptors view scene ...]
        [--scenes 4] [--out benchmarks/results/trail_correspondence.json]

Views are `--set` overrides of the shipped pre-training cfg (`cfgs/trail_models/second_tiny_kitti.yaml`), on the
campaign's pre-training frames (simulator seed 7, made on first use).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

PRETRAIN_CFG = "cfgs/trail_models/second_tiny_kitti.yaml"
_VIEW_KEY = "DATA_CONFIG.TRAIL_VIEWS."


def _aug(flip: bool, rot: float, scale: str, dropout: float, max_points: str, shift: str = "0,0,0") -> List[str]:
    key = _VIEW_KEY + "VIEW_AUG."
    return [key + "FLIP_X", str(flip), key + "FLIP_Y", str(flip), key + "ROT_RANGE", f"{-rot:.8f},{rot:.8f}",
            key + "SCALE_RANGE", scale, key + "TRANSLATE_STD", shift, key + "DROPOUT", str(dropout),
            key + "MAX_POINTS", max_points]


# name -> --set overrides of the per-view augmentation (the shared augmentation is the cfg's)
VIEWS: Dict[str, List[str]] = {
    "shipped": [],  # the cfg's shift-only views: dropout 0.1 and MAX_POINTS 20 000 per view
    "identical": _aug(False, 0.0, "1,1", 0.0, "None"),
    "rigid": _aug(True, 3.14159265, "1,1", 0.0, "None"),  # flips + any yaw, nothing dropped
    "paper": _aug(True, 3.14159265, "0.5,1.5", 0.1, "120000"),  # TraIL-Det §4.1 (dropout 0.1: views.py)
    "paper_no_drop": _aug(True, 3.14159265, "0.5,1.5", 0.0, "None"),
    "paper_cap20k": _aug(True, 3.14159265, "0.5,1.5", 0.1, "20000"),  # the paper's views at the cfg's cap
    "proposalcontrast": _aug(True, 3.14159265, "0.8,1.25", 0.0, "120000"),
    "mild": _aug(False, 0.78539816, "0.8,1.25", 0.1, "120000"),
}
_D = "MODEL.TRAIL.DESCRIPTOR."
DESCRIPTORS: Dict[str, List[str]] = {
    "view": [_D + "BALL_SCALE", "view", _D + "POINT_SET", "view"],  # as ProposalContrast's ball query
    "scene": [_D + "BALL_SCALE", "scene", _D + "POINT_SET", "view"],
    "shared": [_D + "BALL_SCALE", "view", _D + "POINT_SET", "shared"],
    "scene_shared": [_D + "BALL_SCALE", "scene", _D + "POINT_SET", "shared"],
}


def partner_match(rows: torch.Tensor) -> float:
    """rows (B, N, D), b = 2 * scene + view -> % of view-1 rows whose nearest view-2 row is their partner."""
    hits = []
    for b in range(0, rows.shape[0], 2):
        nearest = torch.cdist(rows[b].double(), rows[b + 1].double()).argmin(dim=1)  # (N,)
        hits.append(nearest == torch.arange(rows.shape[1]))
    return float(torch.cat(hits).double().mean() * 100.0)


def load_cfg(overrides: Sequence[str], data_path: Optional[str]):
    from easydict import EasyDict

    from pcdet_trail.config import cfg_from_list, cfg_from_yaml_file

    cfg = cfg_from_yaml_file(str(REPO / PRETRAIN_CFG), EasyDict())
    sets = list(overrides) + (["DATA_CONFIG.DATA_PATH", data_path] if data_path else [])
    if sets:
        cfg_from_list(sets, cfg)
    return cfg


@torch.no_grad()
def measure(view: str, descriptor: str, scenes: int, seed: int, data_path: Optional[str]) -> Dict[str, float]:
    """Raw partner match and the ball's point counts over `scenes` pre-training scenes of one setting."""
    from pcdet_trail.datasets import build_dataloader
    from pcdet_trail.models import build_network, load_data_to_device

    cfg = load_cfg(VIEWS[view] + DESCRIPTORS[descriptor], data_path)
    np.random.seed(seed)
    torch.manual_seed(seed)
    logger = logging.getLogger("pcdet_trail.trail_correspondence")
    dataset, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False, workers=0,
                                     training=True, logger=logger)
    model = build_network(model_cfg=cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset)
    matches, counts, points = [], [], []
    start = time.perf_counter()
    for i in range(scenes):
        batch = load_data_to_device(dataset.collate_batch([dataset[i]]), "cpu")
        group = model.group(batch)
        trail, _ = model.trail_rows(group)  # (2, N, R, W)
        matches.append(partner_match(trail.flatten(2)))
        counts.append(float(group["trail_valid"].sum(-1).float().mean()))
        points.append(float(batch["points"].shape[0]) / 2)
    return {"view": view, "descriptor": descriptor, "match_pct": float(np.mean(matches)),
            "chance_pct": 100.0 / trail.shape[1], "ball_points": float(np.mean(counts)),
            "view_points": float(np.mean(points)), "scenes": scenes, "seconds": time.perf_counter() - start}


def format_table(rows: List[Dict]) -> str:
    descriptors = list(dict.fromkeys(r["descriptor"] for r in rows))
    views = list(dict.fromkeys(r["view"] for r in rows))
    cell = {(r["view"], r["descriptor"]): r for r in rows}
    lines = ["| views | points / view | " + " | ".join(f"match % ({d})" for d in descriptors)
             + " | ball points (view) |", "|---|---:|" + "---:|" * (len(descriptors) + 1)]
    for v in views:
        first = next(cell[(v, d)] for d in descriptors if (v, d) in cell)
        vals = [f"{cell[(v, d)]['match_pct']:.1f}" if (v, d) in cell else "—" for d in descriptors]
        lines.append(f"| {v} | {first['view_points']:.0f} | " + " | ".join(vals) + f" | {first['ball_points']:.1f} |")
    lines.append(f"\nchance {rows[0]['chance_pct']:.2f} %; {rows[0]['scenes']} scenes per cell")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--views", nargs="+", default=list(VIEWS), choices=list(VIEWS))
    p.add_argument("--descriptors", nargs="+", default=list(DESCRIPTORS), choices=list(DESCRIPTORS))
    p.add_argument("--scenes", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data_path", default=None, help="DATA_CONFIG.DATA_PATH (default: the campaign's pre-training "
                                                      "frames, simulated on first use)")
    p.add_argument("--out", default=None, help="a .json for the rows (written to a temp file, then renamed)")
    args = p.parse_args(argv)
    if args.scenes < 1:
        p.error("--scenes: expected a positive integer")
    data_path = args.data_path
    if data_path is None:
        from benchmarks.pretext_screen import PRETRAIN_DATA, simulated

        data_path = str(simulated(REPO / "output" / "pretext_screen", *PRETRAIN_DATA))
    rows = []
    for view in args.views:
        for descriptor in args.descriptors:
            rows.append(measure(view, descriptor, args.scenes, args.seed, data_path))
            print(f"[correspondence] {view:>16} × {descriptor:<12} match {rows[-1]['match_pct']:5.1f} %  "
                  f"ball {rows[-1]['ball_points']:.1f} points", flush=True)
    print(format_table(rows))
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=out.parent, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump({"cfg": PRETRAIN_CFG, "rows": rows}, f, indent=2)
        os.replace(tmp, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
