"""The quickstart's stages (scripts/quickstart.sh runs the set-up, then this): the paper's label-efficiency idea
end to end on the built-in simulator, in minutes on a CPU.

1. simulate a KITTI-format data set (`python -m pcdet_trail.datasets.synthetic`, infos + GT database): 80
   frames of seed 0, the label-efficiency benchmark's fine-tuning set;
2. the pre-trained backbone: the model zoo entry `model_zoo/second_tiny_trail_sim_kitti.pth.xz` (TraIL-Det
   pre-training of SECOND-tiny's backbone on 100 unlabelled frames of another simulator seed, made by the command
   in its card `model_zoo/second_tiny_trail_sim_kitti.json`, checked against the card's sha256), or with
   `--pretrain` that pre-training here (`cfgs/trail_models/second_tiny_kitti.yaml`; ~8 more minutes);
3. fine-tune SECOND (`cfgs/kitti_models/second_tiny.yaml`) on `LABEL_RATIO` of the labelled training frames
   twice, from scratch and from the pre-trained backbone (`--pretrained_model`), same seed (`train.py --seed`),
   same 400 steps; both at once, one core each, as benchmarks/label_efficiency.py runs them, so that with the
   defaults the two runs are that benchmark's runs of the seed; each is evaluated on the val split
   (KITTI evaluator, R11 and R40);
4. print one table shaped like the paper's Table 1 (Car / Pedestrian / Cyclist easy / moderate / hard 3D AP at
   R40, moderate mAP, TraIL-Det - scratch) and the benchmark's figures for these settings (from the card), write
   the table to `<out>/quickstart_table.md` and `results.json`, and save PNGs under `<out>/vis/`: bird's-eye
   views of both models against the ground truth, the fine-tuning (and with `--pretrain` the pre-training) loss
   curves and AP bars, and an interactive 3D page (HTML) of the first val frame per model.

Every step is the command line a user would type (printed before it runs). Before each stage a line shows the
stage, the time spent and an estimate of the time left: per-stage costs (iterations x seconds per iteration on
2 idle cores) rescaled by how fast the finished stages actually ran on this machine. The stages run with
`PCDET_TRAIL_CONSOLE_LEVEL=WARNING` (unless set): the console shows one progress bar per stage, warnings and
errors; each run's `log_train_*.txt` keeps everything (cfg dump, per-iteration and checkpoint lines); a failed
run's log tail is printed.

    python -m pcdet_trail.engine.quickstart --data data/quickstart_kitti --out output/quickstart
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from pcdet_trail.config import ROOT_DIR as REPO
from pcdet_trail.engine.precision import CHOICES as PRECISION_CHOICES
from pcdet_trail.engine.precision import choose as choose_precision
from pcdet_trail.utils.common_utils import CONSOLE_LEVEL_ENV
from pcdet_trail.utils.errors import PcdetTrailError
from pcdet_trail.utils.pickle_io import load_pickle

FINETUNE_CFG = "cfgs/kitti_models/second_tiny.yaml"
PRETRAIN_CFG = "cfgs/trail_models/second_tiny_kitti.yaml"
CLASSES = ("Car", "Pedestrian", "Cyclist")
DIFFICULTIES = ("easy", "moderate", "hard")
# Seconds on 2 idle cores, used until a stage has run: ~1 s per SECOND-tiny fine-tuning iteration at batch 2
# (the README's measurement); a TrailPretrain iteration (2 scenes, 4 views) measured 0.8x its CPU time.
SEC_PER_FRAME_SIM = 0.8
SEC_PER_ITER = {"pretrain": 1.0, "finetune": 1.0, "finetune_parallel": 1.6}  # parallel: two runs, a core each
HEADLINE_PROTOCOL = "v2_s800_bf16"  # the campaign protocol whose figures close the quickstart (its default on a bf16 CPU)
ZOO_CKPT = "model_zoo/second_tiny_trail_sim_kitti.pth.xz"  # its card: model_zoo/second_tiny_trail_sim_kitti.json
PRETRAIN_SEED = 0  # torch / numpy seed of the pre-training (the model zoo entry's)
UNLABELED_SEED = 7  # simulator seed of the unlabelled pre-training set (the model zoo entry's; fine-tuning set: 0)
ACC_ITER = re.compile(r"acc_iter=(\d+)")
SEC_PER_EVAL_FRAME = 0.6
SEC_PER_START = 8.0  # python start-up, imports, model build
PRIOR_S = 120.0  # weight of the static estimates when rescaling them by the measured speed
CHILD_CONSOLE_LEVEL = "WARNING"  # the stages' consoles; cfg dumps, per-iteration and checkpoint lines: log files
LOG_TAIL_LINES = 20  # printed from a failed run's log file: what it did before the error


def campaign_lines(results: Optional[Path] = None) -> List[str]:
    """The benchmark's protocol-v2 figures (benchmarks/results/<HEADLINE_PROTOCOL>, `python -m benchmarks.campaign`),
    when this is a checkout that holds them; [] otherwise."""
    results = Path(results) if results is not None else REPO / "benchmarks" / "results"
    if not (REPO / "benchmarks" / "campaign").is_dir():
        return []
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    from benchmarks.campaign.report import headline
    from benchmarks.campaign.store import ResultStore

    return headline(ResultStore(results), HEADLINE_PROTOCOL)


class QuickstartError(PcdetTrailError):
    """A stage failed or a required file is missing (one line, exit status 1)."""


@dataclass
class Stage:
    name: str
    title: str
    estimate_s: float
    run: Callable[[], None]
    done: Callable[[], bool] = field(default=lambda: False)


def child_env() -> Dict[str, str]:
    """The stages' environment: their consoles show warnings and errors only (the tqdm bars stay), their log
    files keep everything; a PCDET_TRAIL_CONSOLE_LEVEL the user set wins."""
    return {**os.environ, CONSOLE_LEVEL_ENV: os.environ.get(CONSOLE_LEVEL_ENV) or CHILD_CONSOLE_LEVEL}


def _newest_log(log_dir: Optional[Path], since: float) -> Optional[Path]:
    """The newest `log_train_*.txt` in `log_dir` written since `since` (not an earlier run's log)."""
    logs = [p for p in log_dir.glob("log_train_*.txt") if p.stat().st_mtime >= since] if log_dir else []
    return max(logs, key=lambda p: p.stat().st_mtime, default=None)


def _print_log_tail(log: Path, lines: int = LOG_TAIL_LINES) -> None:
    tail = log.read_text(errors="replace").splitlines()[-lines:]
    print(f"---- what the run did last: the last {len(tail)} lines of {log} (its error, if it printed one, is "
          f"above)", *tail, "----", sep="\n", file=sys.stderr, flush=True)


def _command_text(cmd: List) -> str:
    return " ".join(shlex.quote(str(c)) for c in cmd)


def _failed(what: str, returncode: int, cmd: List, log_dir: Optional[Path], since: float) -> QuickstartError:
    """Print the tail of the failed run's log file (its console showed warnings only); the error to raise."""
    log = _newest_log(log_dir, since) if log_dir is not None and log_dir.is_dir() else None
    if log is not None:
        _print_log_tail(log)
    return QuickstartError(f"{what} failed (exit status {returncode})"
                           + (f"; full log {log}" if log is not None else "") + f"; command: {_command_text(cmd)}")


def _run(cmd: List[str], what: str, log_dir: Optional[Path] = None) -> None:
    """Run one stage's command; a failure raises with the tail of its log file printed."""
    print("$ " + _command_text(cmd), flush=True)
    start = time.time() - 1.0  # file-system timestamps may be coarser than time.time()
    proc = subprocess.run([str(c) for c in cmd], cwd=str(REPO), env=child_env())
    if proc.returncode != 0:
        raise _failed(what, proc.returncode, cmd, log_dir, start)


def _stamped(root: Path, stamp: str) -> bool:
    """Whether `root` holds a finished simulation made with `stamp` (frames and seed)."""
    marker = root / ".quickstart_stamp"
    return marker.is_file() and marker.read_text().strip() == stamp


def _iters_done(log_dir: Path, since: float) -> int:
    """The training iteration a run's newest log file last reported (`acc_iter=N`), 0 before the first line."""
    log = _newest_log(log_dir, since) if log_dir.is_dir() else None
    found = ACC_ITER.findall(log.read_text(errors="replace")) if log is not None else []
    return int(found[-1]) if found else 0


def _run_parallel(jobs: Dict[str, Tuple[List, Path]], iters_each: int, poll_s: float = 1.0) -> None:
    """Run the training commands `{what: (cmd, run_dir)}` at once, one thread each, under one progress bar fed
    by their log files (their own bars are off); a failed one stops the others and prints its log tail."""
    import tqdm

    start = time.time() - 1.0
    procs = {}
    for what, (cmd, run_dir) in jobs.items():
        print("$ " + _command_text(cmd), flush=True)
        env = {**child_env(), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "TQDM_DISABLE": "1"}
        procs[what] = (subprocess.Popen([str(c) for c in cmd], cwd=str(REPO), env=env), run_dir)
    failed = None
    with tqdm.tqdm(total=iters_each * len(jobs), desc=f"train x{len(jobs)}", dynamic_ncols=True) as bar:
        while failed is None and any(p.poll() is None for p, _ in procs.values()):
            time.sleep(poll_s)
            bar.update(sum(min(iters_each, _iters_done(d, start)) for _, d in procs.values()) - bar.n)
            failed = next((w for w, (p, _) in procs.items() if p.poll() not in (None, 0)), None)
        failed = failed or next((w for w, (p, _) in procs.items() if p.returncode != 0), None)
        if failed is None:
            bar.update(bar.total - bar.n)
    if failed is not None:
        for proc, _ in procs.values():
            if proc.poll() is None:
                proc.terminate()
                proc.wait()
        proc, run_dir = procs[failed]
        raise _failed(failed, proc.returncode, jobs[failed][0], run_dir, start)


def _fmt(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    return f"{seconds // 60}m{seconds % 60:02d}s"


class Progress:
    """Stage-level progress: elapsed time and time left, the static estimates rescaled by measured speed."""

    def __init__(self, stages: Sequence[Stage], start_time: float):
        self.stages, self.start_time = list(stages), start_time
        self.measured: List[Tuple[float, float]] = []  # (estimate, actual) of the stages that ran

    def time_left(self, index: int) -> float:
        """Estimates of the stages left x measured speed, the speed shrunk towards 1 by PRIOR_S seconds of
        estimate: a short first stage (the simulation) says little about the trainings' speed."""
        actual = sum(a for _, a in self.measured)
        estimate = sum(e for e, _ in self.measured)
        speed = (actual + PRIOR_S) / (estimate + PRIOR_S)
        return speed * sum(s.estimate_s for s in self.stages[index:])

    def announce(self, index: int, skipped: bool = False) -> None:
        stage = self.stages[index]
        print(f"\n==== [quickstart {index + 1}/{len(self.stages)} | {_fmt(time.time() - self.start_time)} elapsed | "
              f"about {_fmt(self.time_left(index))} left] {stage.title}{' (done earlier: skipped)' if skipped else ''}",
              flush=True)

    def run_all(self) -> None:
        for index, stage in enumerate(self.stages):
            if stage.done():
                self.announce(index, skipped=True)
                continue
            self.announce(index)
            t0 = time.time()
            stage.run()
            self.measured.append((stage.estimate_s, time.time() - t0))


def _train_iters(frames: int, batch: int, epochs: int) -> int:
    return max(1, math.ceil(frames / batch)) * epochs


def _last_ckpt(run_dir: Path, epochs: int) -> Path:
    return run_dir / "ckpt" / f"checkpoint_epoch_{epochs}.pth"


def _result_dir(run_dir: Path, epochs: int) -> Path:
    return run_dir / "eval" / "eval_with_train" / f"epoch_{epochs}" / "val"


# ------------------------------------------------------------------------------------------ the table
def ap_table(result_str: str, recall: str = "R40", metric: str = "3d") -> Dict[Tuple[str, str], float]:
    """{(class, difficulty): AP} of one KITTI result.txt (the strict overlap of each class)."""
    from pcdet_trail.engine.eval_utils import parse_kitti_result_str

    out = {}
    for (cls, rec, met), values in parse_kitti_result_str(result_str).items():
        if rec == recall and met == metric:
            out.update({(cls, d): float(v) for d, v in zip(DIFFICULTIES, values)})
    return out


def moderate_mean(table: Dict[Tuple[str, str], float], classes: Sequence[str] = CLASSES) -> Optional[float]:
    values = [table[(c, "moderate")] for c in classes if (c, "moderate") in table]
    return sum(values) / len(values) if values else None


def format_table1(rows: Dict[str, Dict[Tuple[str, str], float]], caption: str,
                  classes: Sequence[str] = CLASSES, diff_row: Optional[Tuple[str, str, str]] = None) -> str:
    """A markdown table shaped like the paper's Table 1: Pre-train. | mAP (Mod.) | <class> Easy Mod. Hard ...;
    `diff_row = (label, a, b)` adds the row a - b."""
    head = ["Pre-train.", "mAP (Mod.)"] + [f"{c} {d}" for c in classes for d in ("Easy", "Mod.", "Hard")]
    lines = [caption, "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def cells(table: Dict[Tuple[str, str], float]) -> List[Optional[float]]:
        return [moderate_mean(table, classes)] + [table.get((c, d)) for c in classes for d in DIFFICULTIES]

    def fmt(v: Optional[float], signed: bool = False) -> str:
        return "n/a" if v is None else (f"{v:+.2f}" if signed else f"{v:.2f}")

    for name, table in rows.items():
        lines.append("| " + " | ".join([name] + [fmt(v) for v in cells(table)]) + " |")
    if diff_row is not None:
        label, a, b = diff_row
        diffs = [None if x is None or y is None else x - y for x, y in zip(cells(rows[a]), cells(rows[b]))]
        lines.append("| " + " | ".join([label] + [fmt(v, signed=True) for v in diffs]) + " |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------ the pipeline
class Quickstart:
    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.data = Path(args.data).resolve()
        self.out = Path(args.out).resolve()
        self.py = sys.executable
        n_train = max(1, args.frames // 2)  # the simulator splits the labelled frames half train, half val
        self.n_train, self.n_val = n_train, max(1, args.frames - n_train)
        self.n_labelled = min(n_train, max(1, int(round(args.label_ratio * n_train))))
        self.finetune_epochs = args.finetune_epochs or max(1, math.ceil(
            args.finetune_iters / _train_iters(self.n_labelled, args.batch, 1)))
        self.runs = {"scratch": self.out / "finetune_scratch", "trail": self.out / "finetune_trail"}
        self.pre_dir = self.out / "pretrain"
        self.unlabeled = Path(f"{self.data}_unlabeled")  # --pretrain: the pre-training set (no labels)
        self.parallel = args.jobs >= 2 and (os.cpu_count() or 1) >= 2
        self.precision = choose_precision(args.precision)  # fine-tunings' arithmetic (pre-training: float32)

    def pretrained_ckpt(self) -> Path:
        if self.args.pretrain:
            return _last_ckpt(self.pre_dir, self.args.pretrain_epochs)
        given = Path(self.args.pretrained_ckpt)
        in_repo = REPO / given  # the default (model_zoo/...) is relative to the checkout, any cwd
        return in_repo if not given.is_absolute() and in_repo.is_file() else given.resolve()

    # -- stages
    def stages(self) -> List[Stage]:
        a = self.args
        iters = _train_iters(self.n_labelled, a.batch, self.finetune_epochs)
        per_iter = SEC_PER_ITER["finetune_parallel"] if self.parallel else 2 * SEC_PER_ITER["finetune"]
        ft_cost = SEC_PER_START + per_iter * iters + 2 * SEC_PER_EVAL_FRAME * self.n_val
        stamp = f"frames={a.frames} seed={a.seed}"
        how = "at once, one core each" if self.parallel else "one after the other"
        return [
            Stage("simulate", f"simulating {a.frames} KITTI-format frames (+ infos, GT database) into {self.data}",
                  SEC_PER_START + SEC_PER_FRAME_SIM * a.frames * 1.1, self.simulate,
                  lambda: _stamped(self.data, stamp) and (self.data / "kitti_infos_val.pkl").is_file()),
            self._backbone_stage(),
            Stage("finetune", f"fine-tuning SECOND on {a.label_ratio:.0%} of the labels ({self.n_labelled} of "
                              f"{self.n_train} frames, {iters} steps) twice, {how}: from scratch and from the "
                              f"TraIL-Det backbone, same seed; then evaluating both on the {self.n_val} val frames",
                  ft_cost, self.finetune_both,
                  lambda: all((_result_dir(r, self.finetune_epochs) / "result.txt").is_file()
                              for r in self.runs.values())),
            Stage("report", "comparing the two fine-tunings (Table 1 of the paper) and saving the PNGs",
                  SEC_PER_START + 4.0 * a.vis_frames + 6.0, self.report),
        ]

    def _backbone_stage(self) -> Stage:
        a = self.args
        if a.pretrain:
            n_pre = max(1, a.pretrain_frames // 2)  # the train half of the unlabelled set
            steps = _train_iters(n_pre, a.pretrain_batch, a.pretrain_epochs)
            cost = (2 * SEC_PER_START + SEC_PER_FRAME_SIM * a.pretrain_frames
                    + SEC_PER_ITER["pretrain"] * steps * a.pretrain_batch / 2)
            return Stage("pretrain", f"pre-training SECOND's backbone with TraIL-Det on {n_pre} unlabelled frames "
                                     f"(simulator seed {a.pretrain_seed}; {steps} steps of {a.pretrain_batch} "
                                     f"scene)", cost, self.pretrain,
                         lambda: self.pretrained_ckpt().is_file())
        return Stage("backbone", f"the pre-trained backbone: {a.pretrained_ckpt} (no pre-training here; "
                                 f"QUICKSTART_PRETRAIN=1 runs it)", 1.0, self.check_backbone)

    def simulate(self) -> None:
        self._simulate(self.data, self.args.frames, self.args.seed, labelled=True)

    def _simulate(self, root: Path, frames: int, seed: int, labelled: bool) -> None:
        import shutil

        if root.exists():
            if any(root.iterdir()) and not (root / ".quickstart_stamp").is_file():
                raise QuickstartError(f"--data {root}: the folder exists and is not a quickstart data set "
                                      f"(no .quickstart_stamp); refusing to overwrite it, pick another folder")
            shutil.rmtree(root)
        root.mkdir(parents=True)
        (root / ".quickstart_stamp").write_text("incomplete\n")  # a killed simulation may be overwritten
        _run([self.py, "-m", "pcdet_trail.datasets.synthetic", "--out", root, "--format", "kitti",
              "--frames", frames, "--seed", seed, *(["--create_infos"] if labelled else [])],
             "simulating the data set")
        (root / ".quickstart_stamp").write_text(f"frames={frames} seed={seed}\n")

    def _train_cmd(self, cfg_file: str, out_dir: Path, epochs: int, extra_set: Sequence[str], data: Path,
                   seed: int, extra_args: Sequence[str] = ()) -> List[str]:
        a = self.args
        return [self.py, "scripts/train.py", "--cfg_file", cfg_file, "--output_dir", out_dir, "--epochs", epochs,
                "--batch_size", a.batch, "--workers", a.workers, "--seed", seed,
                "--logger_iter_interval", a.log_interval, "--max_ckpt_save_num", 1, *extra_args,
                "--set", "DATA_CONFIG.DATA_PATH", data, *extra_set]

    def pretrain(self) -> None:
        a = self.args
        cfg_file = a.pretrain_cfg
        if not (REPO / cfg_file).is_file() and not Path(cfg_file).is_file():
            raise QuickstartError(f"pre-training cfg {cfg_file} not found: TraIL-Det pre-training (TrailPretrain, "
                                  f"cfgs/trail_models/) is not in this checkout; nothing to fine-tune from")
        stamp = f"frames={a.pretrain_frames} seed={a.pretrain_seed}"
        if not _stamped(self.unlabeled, stamp):
            self._simulate(self.unlabeled, a.pretrain_frames, a.pretrain_seed, labelled=False)
        _run(self.pretrain_cmd(), "TraIL-Det pre-training", self.pre_dir)

    def pretrain_cmd(self) -> List[str]:
        """The model zoo entry's pre-training (benchmarks/campaign/inits.py `pretrain_train_args` of `trail`, with
        `train.py --seed 0` for the driver's `--seeded_train 0`) on frames without labels (`DATA_CONFIG.UNLABELED`:
        the same weights bit for bit as the campaign's run over labelled infos, tests/engine/test_quickstart.py)."""
        a = self.args
        cmd = self._train_cmd(a.pretrain_cfg, self.pre_dir, a.pretrain_epochs, ["DATA_CONFIG.UNLABELED", "True"],
                              self.unlabeled, PRETRAIN_SEED)
        cmd[cmd.index("--batch_size") + 1] = a.pretrain_batch
        return cmd

    def check_backbone(self) -> None:
        """The model zoo checkpoint is the file its card describes (sha256); its card's facts are printed."""
        from pcdet_trail.tools.export_pretrained import card_path, verify

        ckpt = self.pretrained_ckpt()
        if not ckpt.is_file():
            raise QuickstartError(f"pre-trained checkpoint {ckpt} missing (--pretrained_ckpt); QUICKSTART_PRETRAIN=1 "
                                  f"pre-trains one here instead")
        if not card_path(ckpt).is_file():
            print(f"{ckpt}: no model-zoo card beside it; used as given", flush=True)
            return
        try:
            card = verify(ckpt)
        except PcdetTrailError as err:
            raise QuickstartError(str(err)) from None
        print(f"{ckpt.name}: sha256 {card['sha256'][:12]}... as its card {card_path(ckpt).name} says; "
              f"{card['parameters']:,} parameters of {', '.join(card['modules'])}", flush=True)
        for line in card.get("summary", []):
            print(f"  {line}", flush=True)

    def finetune_cmd(self, which: str) -> List[str]:
        a = self.args
        extra: List = []
        if which == "trail":
            ckpt = self.pretrained_ckpt()
            if not ckpt.is_file():
                raise QuickstartError(f"pre-trained checkpoint {ckpt} missing: run the pre-training stage first")
            extra = ["--pretrained_model", ckpt]
        if self.precision.use_amp:
            extra.append("--use_amp")
        return self._train_cmd(FINETUNE_CFG, self.runs[which], self.finetune_epochs,
                               ["DATA_CONFIG.LABEL_RATIO", a.label_ratio, "DATA_CONFIG.LABEL_RATIO_SEED", a.seed],
                               self.data, a.seed, extra)

    def finetune(self, which: str) -> None:
        _run(self.finetune_cmd(which), f"fine-tuning ({which})", self.runs[which])

    def finetune_both(self) -> None:
        todo = [w for w, r in self.runs.items()
                if not (_result_dir(r, self.finetune_epochs) / "result.txt").is_file()]
        print(f"arithmetic: {self.precision.reason}", flush=True)
        if not self.parallel:
            for which in todo:
                self.finetune(which)
            return
        total = _train_iters(self.n_labelled, self.args.batch, self.finetune_epochs)
        _run_parallel({f"fine-tuning ({w})": (self.finetune_cmd(w), self.runs[w]) for w in todo}, total)

    # -- report
    def report(self) -> None:
        a = self.args
        names = {"scratch": "Scratch", "trail": "TraIL-Det (ours)"}
        tables, annos = {}, {}
        for key, run_dir in self.runs.items():
            result_dir = _result_dir(run_dir, self.finetune_epochs)
            if not (result_dir / "result.txt").is_file():
                raise QuickstartError(f"{result_dir / 'result.txt'} missing: the {key} fine-tuning did not finish")
            tables[names[key]] = ap_table((result_dir / "result.txt").read_text())
            annos[names[key]] = load_pickle(result_dir / "result.pkl", list, what="result file")
        caption = (f"SECOND (second_tiny) fine-tuned on {a.label_ratio:.0%} of the labels ({self.n_labelled} of "
                   f"{self.n_train} simulated KITTI frames, {_train_iters(self.n_labelled, a.batch, self.finetune_epochs)}"
                   f" steps), 3D AP at R40 on the {self.n_val} val frames; {self._backbone_text()}; seed {a.seed}.")
        text = format_table1(tables, caption, diff_row=("TraIL-Det - Scratch", names["trail"], names["scratch"]))
        print("\n" + text + "\n", flush=True)
        (self.out / "quickstart_table.md").write_text(text + "\n")
        summary = {name: {"moderate_mAP_R40": moderate_mean(t), "AP_R40": {f"{c}/{d}": v for (c, d), v in t.items()}}
                   for name, t in tables.items()}
        (self.out / "results.json").write_text(json.dumps(summary, indent=2))
        for line in self.benchmark_lines() + campaign_lines():
            print(line, flush=True)
        for path in self.save_pngs(tables, annos, names):
            print(f"saved {path}")

    def _backbone_text(self) -> str:
        a = self.args
        if a.pretrain:
            return (f"TraIL-Det pre-trained here {a.pretrain_epochs} epochs on {max(1, a.pretrain_frames // 2)} "
                    f"unlabelled frames (simulator seed {a.pretrain_seed})")
        return f"TraIL-Det backbone: {Path(a.pretrained_ckpt).name}"

    def benchmark_lines(self) -> List[str]:
        """What the benchmark measured with the zoo checkpoint (its card's `benchmark` block): the gain, with its
        interval, or that none is established; and this seed's figures when this run has the card's settings."""
        from pcdet_trail.tools.export_pretrained import card_path

        a = self.args
        card_file = card_path(self.pretrained_ckpt())
        if a.pretrain or not card_file.is_file():
            return []
        bench = json.loads(card_file.read_text()).get("benchmark")
        if not bench or not (bench.get("runs") or bench.get("per_seed")):
            return []
        mine = {"frames": a.frames, "label_ratio": a.label_ratio, "batch": a.batch,
                "steps": _train_iters(self.n_labelled, a.batch, self.finetune_epochs),
                "precision": self.precision.name}
        theirs = {"precision": "float32", **bench["finetune"]}  # cards before 2026-12-25 name no precision: float32
        same = all(theirs.get(k) == v for k, v in mine.items())
        verdict = ""
        if "established" in bench:
            if bench.get("ci95") is None:
                verdict = "; no gain is established (too few runs for an interval)"
            elif bench["established"] and bench["ci95"][0] > 0:
                verdict = "; a gain is established (its 95 % interval excludes 0)"
            else:
                verdict = "; a loss is established (its 95 % interval lies below 0)" \
                    if bench["established"] else "; no gain is established (its 95 % interval includes 0)"
        runs_text = (f"{bench['runs']} times" if "runs" in bench  # cards before 2026-12-25 11:00: paired by seed
                     else f"on seeds {', '.join(bench['per_seed'])}")
        lines = [f"The benchmark ({bench['where']}) fine-tuned this backbone {runs_text}: "
                 f"TraIL-Det - {bench.get('against', 'scratch')} {bench['gain']}{verdict}."]
        if not same:
            f = theirs
            lines.append(f"(Its fine-tunings: {f['frames']} frames, {f['label_ratio']:.0%} labelled, {f['steps']} "
                         f"steps, {f['precision']}; this run: {a.frames} frames, {mine['steps']} steps, "
                         f"{mine['precision']}: another setting, so its figures are not this run's.)")
            return lines
        runs = bench["per_seed"].get(str(a.seed))
        if runs is not None:
            lines.append(f"Its seed {a.seed}: scratch {runs['scratch']:.2f}, TraIL-Det {runs['trail']:.2f} moderate "
                         f"mAP (this run's figures equal them on a CPU of that kind at one thread per run; other "
                         f"CPUs round differently)")
        return lines

    def save_pngs(self, tables: Dict, annos: Dict, names: Dict[str, str]) -> List[Path]:
        from pcdet_trail.engine.tb_logger import read_scalars
        from pcdet_trail.engine.visualization import save_ap_bars, save_comparison_frames, save_loss_curve

        vis = self.out / "vis"
        paths = [save_ap_bars(vis / "ap_bars.png", tables, CLASSES,
                              title=f"3D AP (R40), {self.args.label_ratio:.0%} labels: scratch vs TraIL-Det")]
        if self.args.pretrain:  # the model zoo entry's curves are the benchmark's (BENCHMARKS.md)
            pre = read_scalars(self.pre_dir / "tensorboard")
            pre_tags = ["train/loss", "train/loss_ipd", "train/loss_ics"]  # total = alpha IPD + beta ICS (D&S)
            paths.append(save_loss_curve(vis / "loss_pretrain.png", pre, tags=pre_tags,
                                         title="TraIL-Det pre-training loss (no labels)"))
        ft = {}
        for key, run_dir in self.runs.items():
            for tag, values in read_scalars(run_dir / "tensorboard").items():
                if tag == "train/loss":
                    ft[f"{names[key]}: train/loss"] = values
        paths.append(save_loss_curve(vis / "loss_finetune.png", ft, tags=sorted(ft),
                                     title=f"fine-tuning loss, {self.args.label_ratio:.0%} labels"))
        dataset = self._val_dataset()
        paths += save_comparison_frames(dataset, annos, vis, self.args.vis_frames, self.args.score_thresh)
        return paths + self.save_pages(dataset, annos, vis)

    def save_pages(self, dataset, annos: Dict[str, List[dict]], vis: Path) -> List[Path]:
        """`view3d_<frame>_<model>.html`: the interactive 3D page of the first val frame for each model."""
        from pcdet_trail.engine.viewer3d import save_viewer_html

        sample = dataset[0] if len(dataset) else None
        if sample is None:
            return []
        frame_id, names, paths = str(sample.get("frame_id", 0)), list(dataset.class_names), []
        gt = sample.get("gt_boxes")  # (M, 8): box + 1-based label
        for tag, (model, model_annos) in zip(("scratch", "trail"), annos.items()):
            anno = next((a for a in model_annos if str(a.get("frame_id")) == frame_id), {})
            scores = np.asarray(anno.get("score", np.zeros(0)), dtype=np.float32)  # (P,)
            keep = scores >= self.args.score_thresh
            boxes = np.asarray(anno.get("boxes_lidar", np.zeros((0, 7))), dtype=np.float32).reshape(-1, 7)[keep]
            labels = [names.index(n) + 1 if n in names else 0 for n in np.asarray(anno.get("name", []))[keep]]
            paths.append(save_viewer_html(
                vis / f"view3d_{frame_id}_{tag}.html", sample.get("points"),
                gt_boxes=None if gt is None else gt[:, :7], gt_labels=None if gt is None else gt[:, 7].astype(int),
                pred_boxes=boxes, pred_labels=labels, pred_scores=scores[keep], class_names=names,
                title=f"{model}, frame {frame_id}: predictions with score >= {self.args.score_thresh:g}",
                score_thresh=self.args.score_thresh))  # the slider starts where the title says
        return paths

    def _val_dataset(self):
        from pcdet_trail.datasets import build_dataloader
        from pcdet_trail.engine.cli import load_cfg, reset_global_cfg

        cfg = load_cfg(str(REPO / FINETUNE_CFG), ["DATA_CONFIG.DATA_PATH", str(self.data)], reset_global_cfg())
        dataset, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False, workers=0,
                                         training=False)
        return dataset


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="TraIL-Det end to end on simulated KITTI data (scripts/quickstart.sh)")
    p.add_argument("--data", default="data/quickstart_kitti", help="where the simulated data set goes")
    p.add_argument("--out", default="output/quickstart", help="the experiment folder (runs, table, vis/)")
    p.add_argument("--frames", type=int, default=80, help="labelled frames simulated (half train, half val)")
    p.add_argument("--seed", type=int, default=0, help="simulator, label-subset and fine-tuning seed")
    p.add_argument("--label_ratio", type=float, default=0.2, help="fraction of the training labels fine-tuned on")
    p.add_argument("--finetune_iters", type=int, default=400, help="optimiser steps of each fine-tuning")
    p.add_argument("--finetune_epochs", type=int, default=None, help="epochs instead of --finetune_iters")
    p.add_argument("--pretrained_ckpt", default=ZOO_CKPT,
                   help="the TraIL-Det backbone fine-tuned from (default: the model zoo entry, checked against "
                        "its card)")
    p.add_argument("--pretrain", action="store_true",
                   help="pre-train the backbone here instead (the zoo entry's recipe: --pretrain_frames frames "
                        "of simulator seed --pretrain_seed, --pretrain_cfg, --pretrain_epochs of --pretrain_batch)")
    p.add_argument("--pretrain_frames", type=int, default=200, help="unlabelled frames simulated (train half used)")
    p.add_argument("--pretrain_seed", type=int, default=UNLABELED_SEED, help="their simulator seed")
    p.add_argument("--pretrain_epochs", type=int, default=4, help="4 x 100 frames = the zoo entry's 400 steps")
    p.add_argument("--pretrain_batch", type=int, default=1, help="scenes per pre-training step (two views each)")
    p.add_argument("--pretrain_cfg", default=PRETRAIN_CFG, help="TrailPretrain cfg of SECOND's backbone")
    p.add_argument("--jobs", type=int, default=2, help="2: both fine-tunings at once, one core each (1: in turn)")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--workers", type=int, default=0)
    p.add_argument("--log_interval", type=int, default=10)
    p.add_argument("--vis_frames", type=int, default=4, help="val frames drawn as bird's-eye views")
    p.add_argument("--score_thresh", type=float, default=0.3)
    p.add_argument("--precision", default="auto", choices=PRECISION_CHOICES,
                   help="the fine-tunings' arithmetic: auto (bf16 autocast on a CPU with AMX / AVX512-BF16, else "
                        "float32), fp32 or bf16")
    p.add_argument("--start_time", type=float, default=None, help="epoch seconds the run began (ETA includes it)")
    args = p.parse_args(argv)
    for key in ("frames", "pretrain_frames", "pretrain_epochs", "pretrain_batch", "finetune_iters", "batch", "jobs"):
        if getattr(args, key) < 1:
            p.error(f"--{key} must be >= 1, got {getattr(args, key)}")
    if args.finetune_epochs is not None and args.finetune_epochs < 1:
        p.error(f"--finetune_epochs must be >= 1, got {args.finetune_epochs}")
    if args.frames < 2 or args.pretrain_frames < 2:
        p.error("--frames and --pretrain_frames must be >= 2 (half train, half val)")
    if not 0.0 < args.label_ratio <= 1.0:
        p.error(f"--label_ratio must be in (0, 1], got {args.label_ratio}")
    return args


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = parse_args(argv)
    qs = Quickstart(args)
    qs.out.mkdir(parents=True, exist_ok=True)
    start = args.start_time or time.time()
    Progress(qs.stages(), start).run_all()
    runs = ([qs.pre_dir] if args.pretrain else []) + list(qs.runs.values())
    print(f"\n==== [quickstart done in {_fmt(time.time() - start)}] table {qs.out / 'quickstart_table.md'}, "
          f"PNGs {qs.out / 'vis'}, runs {', '.join(map(str, runs))}", flush=True)
    return 0


if __name__ == "__main__":
    from pcdet_trail.engine.cli import run_guarded

    sys.exit(run_guarded(lambda: main(), "quickstart"))
