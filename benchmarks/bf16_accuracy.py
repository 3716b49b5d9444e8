"""Does bf16 keep the accuracy? (issue #14, item 4) — SECOND trained and evaluated in float32 and in bfloat16.

On the quickstart's data and schedule (the simulator's KITTI-format set, `cfgs/kitti_models/second_tiny.yaml`
fine-tuned from scratch on LABEL_RATIO of the training labels, `--fix_random_seed`), four cells:

    train fp32, eval fp32   the reference
    train fp32, eval bf16   `scripts/test.py --use_amp` on the fp32 checkpoint      (goal: within 0.3 mAP)
    train bf16, eval bf16   `scripts/train.py --use_amp` (its evaluation after training runs in bf16 too)
                                                                                       (goal: within 1.0 mAP)
    train bf16, eval fp32   the bf16-trained checkpoint evaluated in float32

Moderate mAP = mean of Car / Pedestrian / Cyclist moderate 3D AP at R40 (KITTI evaluator). On a CPU without AMX
or AVX512-BF16 the bf16 runs are forced with `PCDET_TRAIL_FORCE_BF16=1`: oneDNN then emulates bf16, so the numbers
are those of real bf16 arithmetic but the runs are several times slower than float32 (the wall times are
printed; they say nothing about bf16 speed on an AMX machine). `--extra_ckpt CFG CKPT DATA` also evaluates one
more float32 checkpoint (e.g. a label-efficiency run with a higher mAP) in both precisions.

    python benchmarks/bf16_accuracy.py --out output/bf16_accuracy                # ~40 min on 2 cores, emulated
    python benchmarks/bf16_accuracy.py --out /tmp/bf16 --frames 8 --epochs 2    # the pipeline in minutes
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))  # label_efficiency's runner

FINETUNE_CFG = "cfgs/kitti_models/second_tiny.yaml"
CLASSES = ("Car", "Pedestrian", "Cyclist")
GOALS = {("fp32", "bf16"): 0.3, ("bf16", "bf16"): 1.0}  # |delta moderate mAP| allowed, issue #14 item 4
FORCE_ENV = "PCDET_TRAIL_FORCE_BF16"


def run_logged(cmd: Sequence, log_file: Path, env_extra: Optional[Dict[str, str]] = None,
               threads: Optional[int] = None) -> float:
    """label_efficiency's runner (output appended to `log_file`, seconds taken, the log's tail on failure)."""
    from label_efficiency import _run

    return _run(cmd, log_file, threads, env_extra, tool="bf16_accuracy")


def find_result(folder: Path) -> Path:
    """The one result.txt an evaluation wrote under `folder`."""
    found = sorted(folder.rglob("result.txt"))
    if len(found) != 1:
        raise SystemExit(f"bf16_accuracy: error: expected one result.txt under {folder}, found {len(found)}")
    return found[0]


def moderate_map(result_file: Path) -> Tuple[float, Dict[str, float]]:
    """(moderate mAP, {class: moderate 3D AP R40}) of a KITTI result.txt."""
    from pcdet_trail.engine.quickstart import ap_table

    table = ap_table(result_file.read_text())
    per_class = {c: table[(c, "moderate")] for c in CLASSES if (c, "moderate") in table}
    if not per_class:
        raise SystemExit(f"bf16_accuracy: error: {result_file} has no moderate 3D AP R40 line")
    return sum(per_class.values()) / len(per_class), per_class


class Bf16Accuracy:
    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.out = Path(args.out).resolve()
        self.data = Path(args.data).resolve() if args.data else self.out / "data"
        self.py = sys.executable
        self.threads = max(1, (os.cpu_count() or 1) // max(1, args.jobs))
        self.wall: Dict[str, float] = {}

    def simulate(self) -> None:
        stamp = f"frames={self.args.frames} seed={self.args.seed}"
        if (self.data / ".bf16_stamp").is_file() and (self.data / ".bf16_stamp").read_text() == stamp:
            return
        if self.args.data and (self.data / "ImageSets").is_dir():
            return  # a user's existing KITTI-format set (e.g. the quickstart's): used as it is
        self.wall["simulate"] = run_logged(
            [self.py, "-m", "pcdet_trail.datasets.synthetic", "--out", self.data, "--format", "kitti", "--frames",
             self.args.frames, "--seed", self.args.seed, "--create_infos"], self.out / "logs" / "simulate.log")
        (self.data / ".bf16_stamp").write_text(stamp)

    def train(self, precision: str) -> Path:
        """Train in `precision`; its checkpoint (train.py evaluates it after training in the same precision)."""
        a = self.args
        run_dir = self.out / f"train_{precision}"
        ckpt = run_dir / "ckpt" / f"checkpoint_epoch_{a.epochs}.pth"
        if ckpt.is_file() and (run_dir / "eval").is_dir():
            return ckpt
        amp = ["--use_amp"] if precision == "bf16" else []
        cmd = [self.py, "scripts/train.py", "--cfg_file", FINETUNE_CFG, "--output_dir", run_dir, "--epochs", a.epochs,
               "--batch_size", a.batch, "--workers", 0, "--fix_random_seed", "--max_ckpt_save_num", 1,
               "--logger_iter_interval", 50, *amp, "--set", "DATA_CONFIG.DATA_PATH", self.data,
               "DATA_CONFIG.LABEL_RATIO", a.label_ratio, "DATA_CONFIG.LABEL_RATIO_SEED", a.seed]
        self.wall[f"train_{precision}"] = run_logged(cmd, run_dir / "run.log", self._env(precision), self.threads)
        return ckpt

    def evaluate(self, name: str, cfg_file: str, ckpt: Path, data: Path, precision: str) -> Path:
        out_dir = self.out / "eval" / f"{name}_eval_{precision}"
        done = list(out_dir.rglob("result.txt")) if out_dir.is_dir() else []
        if len(done) == 1:
            return done[0]
        amp = ["--use_amp"] if precision == "bf16" else []
        cmd = [self.py, "scripts/test.py", "--cfg_file", cfg_file, "--ckpt", ckpt, "--output_dir", out_dir,
               "--batch_size", self.args.batch, "--workers", 0, *amp, "--set", "DATA_CONFIG.DATA_PATH", data]
        self.wall[f"{name}_eval_{precision}"] = run_logged(cmd, out_dir / "run.log", self._env(precision),
                                                           self.threads)
        return find_result(out_dir)

    @staticmethod
    def _env(precision: str) -> Dict[str, str]:
        return {FORCE_ENV: "1"} if precision == "bf16" else {FORCE_ENV: "0"}

    def _parallel(self, fn, items: Sequence) -> List:
        with ThreadPoolExecutor(max_workers=max(1, self.args.jobs)) as pool:
            return list(pool.map(lambda item: fn(*item), items))

    def run(self) -> Dict:
        self.out.mkdir(parents=True, exist_ok=True)
        self.simulate()
        ckpts = dict(zip(("fp32", "bf16"), self._parallel(self.train, [("fp32",), ("bf16",)])))
        cells = {("fp32", "fp32"): find_result(self.out / "train_fp32" / "eval")}
        evals = [("quickstart_fp32", FINETUNE_CFG, ckpts["fp32"], self.data, "bf16"),
                 ("quickstart_bf16", FINETUNE_CFG, ckpts["bf16"], self.data, "fp32")]
        if self.args.extra_ckpt:
            cfg, ckpt, data = self.args.extra_ckpt
            evals += [("extra", cfg, Path(ckpt).resolve(), Path(data).resolve(), p) for p in ("fp32", "bf16")]
        found = self._parallel(self.evaluate, evals)
        cells[("fp32", "bf16")] = found[0]
        cells[("bf16", "bf16")] = find_result(self.out / "train_bf16" / "eval")
        cells[("bf16", "fp32")] = found[1]
        rows = {cell: moderate_map(path) for cell, path in cells.items()}
        extra = {p: moderate_map(path) for (_, _, _, _, p), path in zip(evals[2:], found[2:])}
        return self.report(rows, extra)

    def report(self, rows: Dict, extra: Dict) -> Dict:
        ref = rows[("fp32", "fp32")][0]
        lines = [f"| train | eval | {' | '.join(CLASSES)} | moderate mAP | Δ vs fp32/fp32 | goal |",
                 "|---|---|" + "---:|" * (len(CLASSES) + 3)]
        verdict = {}
        for (train, ev), (m_ap, per_class) in rows.items():
            delta = m_ap - ref
            goal = GOALS.get((train, ev))
            ok = None if goal is None else abs(delta) <= goal
            verdict[f"train_{train}_eval_{ev}"] = {"moderate_mAP": m_ap, "per_class": per_class, "delta": delta,
                                                   "goal": goal, "within_goal": ok}
            goal_text = "—" if goal is None else f"±{goal} {'met' if ok else 'MISSED'}"
            lines.append(f"| {train} | {ev} | " + " | ".join(f"{per_class.get(c, float('nan')):.2f}" for c in CLASSES)
                         + f" | {m_ap:.2f} | {delta:+.2f} | {goal_text} |")
        if extra:
            e_ref = extra["fp32"][0]
            for ev, (m_ap, per_class) in extra.items():
                verdict[f"extra_eval_{ev}"] = {"moderate_mAP": m_ap, "per_class": per_class, "delta": m_ap - e_ref}
                lines.append(f"| extra ckpt (fp32) | {ev} | "
                             + " | ".join(f"{per_class.get(c, float('nan')):.2f}" for c in CLASSES)
                             + f" | {m_ap:.2f} | {m_ap - e_ref:+.2f} (vs its fp32 eval) | "
                             + ("±0.3 " + ("met" if abs(m_ap - e_ref) <= 0.3 else "MISSED") if ev == "bf16" else "—")
                             + " |")
        wall = " · ".join(f"{k} {v / 60:.1f} min" for k, v in self.wall.items())
        if "train_fp32" in self.wall and "train_bf16" in self.wall:
            wall += f" · bf16/fp32 training time {self.wall['train_bf16'] / self.wall['train_fp32']:.2f}x"
        text = "\n".join(lines) + f"\n\nwall time (this invocation, {self.args.jobs} job(s) at a time): {wall or '—'}\n"
        print("\n" + text, flush=True)
        (self.out / "results.md").write_text(text)
        (self.out / "results.json").write_text(json.dumps({"cells": verdict, "wall_s": self.wall,
                                                           "args": vars(self.args)}, indent=2, default=str))
        self.plot(verdict)
        return verdict

    def plot(self, verdict: Dict) -> Optional[Path]:
        try:
            import matplotlib
            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError:
            print("bf16_accuracy: matplotlib missing, no PNG", flush=True)
            return None
        names = list(verdict)
        fig, ax = plt.subplots(figsize=(7, 3.2))
        ax.bar(range(len(names)), [verdict[n]["moderate_mAP"] for n in names],
               color=["#4c72b0" if "eval_fp32" in n else "#dd8452" for n in names])
        ax.set_xticks(range(len(names)), [n.replace("_", "\n", 1).replace("_eval", "\neval") for n in names],
                      fontsize=7)
        ax.set_ylabel("moderate mAP (3D R40)")
        ax.set_title("SECOND-tiny: float32 vs bfloat16 (blue: fp32 eval, orange: bf16 eval)", fontsize=9)
        fig.tight_layout()
        path = self.out / "bf16_accuracy.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        return path


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="float32 vs bfloat16 accuracy of SECOND on the quickstart's data")
    p.add_argument("--out", default=str(REPO / "output" / "bf16_accuracy"))
    p.add_argument("--data", default=None, help="an existing KITTI-format set (default: simulate into <out>/data)")
    p.add_argument("--frames", type=int, default=40, help="frames simulated (the quickstart's 40)")
    p.add_argument("--seed", type=int, default=0, help="simulator and label-subset seed")
    p.add_argument("--label_ratio", type=float, default=0.2)
    p.add_argument("--epochs", type=int, default=100, help="the quickstart's fine-tuning epochs")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--jobs", type=int, default=2, help="runs at a time, the cores split between them")
    p.add_argument("--extra_ckpt", nargs=3, metavar=("CFG", "CKPT", "DATA"), default=None,
                   help="one more float32 checkpoint evaluated in fp32 and bf16")
    args = p.parse_args(argv)
    if args.frames < 4 or args.epochs < 1 or args.jobs < 1 or not 0 < args.label_ratio <= 1:
        p.error("--frames >= 4, --epochs >= 1, --jobs >= 1 and 0 < --label_ratio <= 1")
    return args


def main(argv: Optional[Sequence[str]] = None) -> int:
    Bf16Accuracy(parse_args(argv)).run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
