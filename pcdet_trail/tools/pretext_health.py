"""Did a TraIL-Det pre-training use its descriptor? The after-the-run health check of the shortcut measures.

    python -m pcdet_trail.tools.pretext_health OUTPUT_DIR [--total_steps N]

OUTPUT_DIR is a pre-training run's output folder (its `tensorboard/` holds `scalars.jsonl`) or a scalar file. The
training log holds, every `MODEL.TRAIL.HEALTH.INTERVAL` steps, the IPD accuracy with view 2's geometry and with its
backbone features permuted (`pcdet_trail/trail/health.py`). Printed: the measures, then the verdict of
`pretext_health`: the descriptor used (intact − geometry-permuted accuracy ≥ 5 points over the second half of the
run) and the pretext not solved (≥ 90 %) in its first 10 % of the steps. Exit status 0 when both hold, 1 when not.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Dict, List, Optional

from pcdet_trail.engine.tb_logger import read_scalars
from pcdet_trail.trail.health import EARLY_FRACTION, SOLVED_ACC, USED_MARGIN, pretext_health
from pcdet_trail.utils.errors import MissingFileError

MEASURES = ("ipd_acc", "ipd_acc_geometry_permuted", "ipd_acc_features_permuted", "ipd_acc_chance")


def shortcut_records(path: Path) -> List[Dict[str, float]]:
    """[{'step', 'ipd_acc', 'ipd_acc_geometry_permuted', ...}] of the steps that carry the shortcut measure."""
    scalars = read_scalars(path)
    by_tag = {name: dict(scalars.get(f"train/{name}", [])) for name in MEASURES}
    steps = sorted(set(by_tag["ipd_acc_geometry_permuted"]) & set(by_tag["ipd_acc"]))
    return [{"step": step, **{name: by_tag[name][step] for name in MEASURES if step in by_tag[name]}}
            for step in steps]


def last_step(path: Path) -> int:
    losses = read_scalars(path).get("train/loss", [])
    return max((step for step, _ in losses), default=0)


def format_report(records: List[Dict[str, float]], verdict: Dict[str, object]) -> str:
    lines = ["| step | ipd_acc | geometry permuted | features permuted | chance |", "|---:|---:|---:|---:|---:|"]
    for r in records:
        lines.append(f"| {r['step']} | {r['ipd_acc']:.1f} | {r['ipd_acc_geometry_permuted']:.1f} | "
                     f"{r.get('ipd_acc_features_permuted', float('nan')):.1f} | {r.get('ipd_acc_chance', float('nan')):.2f} |")
    lines += ["",
              f"descriptor used: {'yes' if verdict['descriptor_used'] else 'NO'} (intact − geometry-permuted "
              f"{verdict['geometry_gap']:.1f} points over the second half, needs >= {USED_MARGIN:g})",
              f"backbone used: {'yes' if verdict['backbone_used'] else 'NO'} (intact − features-permuted "
              f"{verdict['features_gap']:.1f} points, needs >= {USED_MARGIN:g})",
              f"not solved early: {'yes' if verdict['not_solved_early'] else 'NO'} (highest ipd_acc in the first "
              f"{EARLY_FRACTION:.0%} of the steps {verdict['early_max_ipd_acc']:.1f} %, solved from {SOLVED_ACC:g} %)",
              f"pretext health: {'PASSED' if verdict['passed'] else 'FAILED'}"]
    return "\n".join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("output_dir", type=Path, help="a pre-training run's output folder, or its scalars.jsonl")
    parser.add_argument("--total_steps", type=int, default=None, help="steps of the run (default: its last logged)")
    args = parser.parse_args(argv)
    path = args.output_dir / "tensorboard" if (args.output_dir / "tensorboard").is_dir() else args.output_dir
    try:
        records = shortcut_records(path)
        total = args.total_steps or last_step(path)
        verdict = pretext_health(records, total)
    except (MissingFileError, ValueError) as error:
        print(f"pretext_health: error: {path}: {error}", file=sys.stderr)
        return 2
    print(format_report(records, verdict))
    return 0 if verdict["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
