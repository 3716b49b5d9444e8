"""The model zoo entry of a label-efficiency run: its TraIL-Det pre-training checkpoint cut to the backbone
(`python -m pcdet_trail.tools.export_pretrained`), with a card that holds the commands that made it, its data, its
linear-probe figures and the fine-tuning results of the same run folder, seed by seed.

    python benchmarks/make_zoo_entry.py --run /work/le_tr --probe /work/probe_zoo/probe.json \\
        --out model_zoo/second_tiny_trail_sim_kitti.pth.xz

`--run` is a `benchmarks/label_efficiency.py --out` folder (`runs/second/pretrain_trail/`, `finetune_{scratch,trail}_
r20_s<seed>/`); `--command` is the driver command line that made it (stored verbatim); `--probe` a `probe.json` of
`python -m pcdet_trail.tools.probe` run on the exported file. The quickstart prints the card's `summary` lines and,
when its settings are the card's `benchmark.finetune` ones, the per-seed figures of its seed.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

RATIO_TAG = "r20"


def per_seed(run: Path, seeds: Sequence[int]) -> Dict[str, Dict[str, float]]:
    """{seed: {'scratch': mAP, 'trail': mAP}} for the seeds where both 20 % fine-tunings finished."""
    from paired_runs import newest_result, read_scores

    out = {}
    for seed in seeds:
        scores = {}
        for variant in ("scratch", "trail"):
            result = newest_result(run / "runs" / "second" / f"finetune_{variant}_{RATIO_TAG}_s{seed}")
            if result is not None:
                scores[variant] = round(read_scores(result)["mAP"], 2)
        if len(scores) == 2:
            out[str(seed)] = scores
    return out


def gain_text(runs: Dict[str, Dict[str, float]]) -> str:
    diffs = np.array([r["trail"] - r["scratch"] for r in runs.values()])
    if len(diffs) < 2:
        return f"{diffs.mean():+.2f} (one seed)"
    se = diffs.std(ddof=1) / np.sqrt(len(diffs))
    return f"{diffs.mean():+.2f} ± {se:.2f} SE moderate mAP, above in {int((diffs > 0).sum())}/{len(diffs)} seeds"


def probe_lines(probe: Optional[Path]) -> List[str]:
    if probe is None:
        return []
    results = json.loads(probe.read_text())["results"]
    ours = next(iter(results))
    randoms = [name for name in results if name.startswith("random init")]

    def fmt(key: str) -> str:
        return (f"{results[ours][key]:.3f} vs " + " / ".join(f"{results[r][key]:.3f}" for r in randoms))

    return [f"linear probe of frozen BEV features on the fine-tuning set, this backbone vs {len(randoms)} random inits: "
            f"Car-cell AP {fmt('Car_ap')}, Car centre-offset R² {fmt('offset_r2')}"]


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, required=True, help="a benchmarks/label_efficiency.py --out folder")
    p.add_argument("--command", required=True, help="the driver command line that made --run")
    p.add_argument("--out", type=Path, required=True, help="model_zoo/<name>.pth.xz")
    p.add_argument("--probe", type=Path, default=None, help="probe.json of the exported checkpoint")
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    p.add_argument("--frames", type=int, default=80, help="labelled frames of the fine-tuning set")
    p.add_argument("--steps", type=int, default=400, help="fine-tuning steps")
    return p.parse_args(argv)


def main(argv: Optional[Sequence[str]] = None) -> int:
    from pcdet_trail.tools import export_pretrained

    args = parse_args(argv)
    ckpt = args.run / "runs" / "second" / "pretrain_trail" / "ckpt" / "checkpoint_epoch_3.pth"
    runs = per_seed(args.run, args.seeds)
    if not runs:
        raise SystemExit(f"make_zoo_entry: error: no finished 20 % scratch / trail pair under {args.run}/runs/second")
    pretrain_cfg = args.run / "cfgs" / "second_trail_kitti.yaml"
    meta = {
        "made_by": [args.command,
                    f"python -m pcdet_trail.tools.export_pretrained --ckpt <run>/runs/second/pretrain_trail/ckpt/"
                    f"checkpoint_epoch_3.pth --out {args.out}",
                    "python " + " ".join(sys.argv)],
        "pretraining": {"cfg": pretrain_cfg.read_text() if pretrain_cfg.is_file() else None,
                        "data": "simulated KITTI-format frames, `python -m pcdet_trail.datasets.synthetic --format "
                                "kitti --frames 200 --seed 7` (the train half: 100 frames), labels never read",
                        "seed": 0, "epochs": 3, "views": "translate (a shift per view; no flips, rotation, scaling)"},
        "summary": [f"pre-trained without labels by benchmarks/label_efficiency.py (in-domain, translation views, "
                    f"3 epochs over 100 frames of simulator seed 7); fine-tuning set: seed 0"] + probe_lines(args.probe),
        "probe": json.loads(args.probe.read_text())["results"] if args.probe else None,
        "benchmark": {"where": "BENCHMARKS.md, SECOND-tiny at 20 % of the labels",
                      "finetune": {"frames": args.frames, "label_ratio": 0.2, "batch": 2, "steps": args.steps},
                      "per_seed": runs, "gain": gain_text(runs)},
    }
    with tempfile.TemporaryDirectory() as tmp:
        meta_file = Path(tmp) / "meta.json"
        meta_file.write_text(json.dumps(meta))
        return export_pretrained.main(["--ckpt", str(ckpt), "--out", str(args.out), "--meta", str(meta_file)])


if __name__ == "__main__":
    sys.exit(main())
