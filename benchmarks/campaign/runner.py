"""One run of the campaign: its data, its init, `scripts/train.py`, its evaluations and its result file.

A fine-tuning run is `benchmarks/label_efficiency.py --seeded_train <nuisance seed> -- <train.py arguments>`
(python, numpy and torch seeded before anything is built) with `DATA_CONFIG.LABEL_RATIO_SEED <subset seed>`,
`OPTIMIZATION.EMA_DECAY` of the protocol, and `--pretrained_model` for every init but scratch. train.py evaluates
the last epoch's weights and their average (`eval/eval_with_train{,_ema}/epoch_<E>/val/`); the result file holds
both, with the val-frame bootstrap of each when asked.
"""
from __future__ import annotations

import contextlib
import hashlib
import os
import shlex
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from benchmarks.campaign import stats
from benchmarks.campaign.inits import InitMaker
from benchmarks.campaign.plan import RunSpec
from benchmarks.campaign.protocols import Protocol, get_protocol
from benchmarks.campaign.store import SCHEMA, ResultStore

REPO = Path(__file__).resolve().parents[2]
CLASSES = ("Car", "Pedestrian", "Cyclist")
SEEDED_TRAIN = ["benchmarks/label_efficiency.py", "--seeded_train"]


def cmd_text(cmd: Sequence) -> str:
    return " ".join(shlex.quote(str(c)) for c in cmd)


def run_logged(cmd: Sequence, log_file: Path, threads: int, cost: Optional[Dict] = None) -> float:
    """Run `cmd` in the repo root at `threads` threads, output appended to `log_file`; seconds taken. `cost`, when
    given, receives what the command itself used (`wall_s`, `cpu_s` = user + system, `max_rss_mb` = its peak
    resident memory), read from the kernel's accounting of that one child (`os.wait4`)."""
    log_file.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), TQDM_DISABLE="1")
    t0 = time.time()
    with open(log_file, "a") as log:
        log.write(f"\n$ OMP_NUM_THREADS={threads} {cmd_text(cmd)}\n")
        log.flush()
        proc = subprocess.Popen([str(c) for c in cmd], cwd=str(REPO), stdout=log, stderr=subprocess.STDOUT, env=env)
        try:
            _, status, usage = os.wait4(proc.pid, 0)
        except BaseException:
            proc.kill()
            proc.wait()
            raise
        proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.time() - t0
    if proc.returncode != 0:
        tail = "\n".join(log_file.read_text(errors="replace").splitlines()[-12:])
        raise SystemExit(f"campaign: error: command failed (exit {proc.returncode}): {cmd_text(cmd)}\n{tail}")
    if cost is not None:  # ru_maxrss is in KiB on Linux
        cost.update(wall_s=round(wall, 1), cpu_s=round(usage.ru_utime + usage.ru_stime, 1),
                    max_rss_mb=round(usage.ru_maxrss / 1024.0, 1), threads=threads)
    return wall


def machine_facts() -> Dict:
    import platform

    import torch

    cpu, flags = platform.processor() or "unknown", []
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and cpu in ("unknown", "", platform.processor()):
                cpu = line.split(":", 1)[1].strip()
            if line.startswith("flags"):
                have = set(line.split(":", 1)[1].split())
                flags = sorted(have & {"avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile"})
                break
    except OSError:
        pass
    return {"cpu": cpu, "cpu_flags": flags, "cores": os.cpu_count(), "torch": torch.__version__,
            "python": platform.python_version()}


def code_version(repo: Path = REPO) -> str:
    """The checkout's commit, `+uncommitted` when tracked files differ from it: two runs of one seed agree bit for
    bit only on one machine *and* one code version (a change that moves float32 rounding moves the run)."""
    head = subprocess.run(["git", "-C", str(repo), "rev-parse", "--short=10", "HEAD"], capture_output=True, text=True)
    if head.returncode != 0:
        return "unknown (not a git checkout)"
    dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    return head.stdout.strip() + ("+uncommitted" if dirty else "")


def moderate_maps(result_text: str) -> Dict:
    """{'mAP_3d_R40', 'mAP_3d_R11' (moderate, over Car / Pedestrian / Cyclist), 'ap': {cls: {metric_R: [e, m, h]}}}."""
    from pcdet_trail.engine.eval_utils import moderate_map, parse_kitti_result_str

    table = parse_kitti_result_str(result_text)
    ap: Dict = {}
    for (cls, recall, metric), values in sorted(table.items()):
        ap.setdefault(cls, {})[f"{metric}_{recall}"] = [round(v, 4) for v in values]
    return {"mAP_3d_R40": moderate_map(result_text, "3d", "R40", list(CLASSES)),
            "mAP_3d_R11": moderate_map(result_text, "3d", "R11", list(CLASSES)), "ap": ap}


class Runner:
    def __init__(self, protocol: Protocol, work: Path, store: ResultStore, threads: int = 1, bootstrap: int = 0):
        self.protocol, self.work, self.store = protocol, Path(work).resolve(), store
        self.threads, self.bootstrap = threads, bootstrap
        self._data_lock = threading.Lock()
        self.inits = InitMaker(self.work, protocol, self.data_for, self.seeded_train)

    # -- data
    def data_for(self, seed: int, frames: int) -> Path:
        """The simulated KITTI-format set (infos and GT database made), simulated once."""
        root = self.work / "data" / f"sim_kitti_s{seed}_{frames}"
        with self._data_lock:
            self._simulate(root, seed, frames)
        return root

    def _simulate(self, root: Path, seed: int, frames: int) -> None:
        if not (root / "kitti_dbinfos_train.pkl").is_file():
            run_logged([sys.executable, "-m", "pcdet_trail.datasets.synthetic", "--out", root, "--format", "kitti",
                        "--frames", frames, "--seed", seed, "--create_infos", "--workers", 1],
                       self.work / "logs" / f"simulate_{root.name}.log", self.threads)

    def seeded_train(self, seed: int, train_args: List[str], log: Path, cost: Optional[Dict] = None) -> float:
        return run_logged([sys.executable, *SEEDED_TRAIN, seed, "--", *train_args], log, self.threads, cost)

    # -- one fine-tuning
    def run_dir(self, spec: RunSpec) -> Path:
        return self.work / "runs" / spec.protocol / spec.run_id

    def finetune_sets(self, spec: RunSpec, data: Path) -> List[str]:
        return ["DATA_CONFIG.DATA_PATH", str(data), "DATA_CONFIG.LABEL_RATIO", f"{spec.ratio:g}",
                "DATA_CONFIG.LABEL_RATIO_SEED", str(spec.subset_seed),
                "OPTIMIZATION.EMA_DECAY", f"{self.protocol.ema_decay:g}", *self.protocol.finetune_sets]

    def train_args(self, spec: RunSpec, data: Path, init: Optional[Path]) -> List[str]:
        p = self.protocol
        args = ["--cfg_file", p.detector_cfg, "--output_dir", str(self.run_dir(spec)),
                "--epochs", str(p.epochs(spec.ratio)), "--batch_size", str(p.batch), "--workers", "0",
                "--max_ckpt_save_num", str(p.kept_checkpoints),
                "--ckpt_save_interval", str(p.checkpoint_interval(spec.ratio)), "--logger_iter_interval", "50"]
        if init is not None:
            args += ["--pretrained_model", str(init)]
        return args + ["--set", *self.finetune_sets(spec, data)]

    def eval_dir(self, spec: RunSpec, weights: str) -> Path:
        """Where the evaluation of `weights` ('final', 'ema', 'final_pbn', 'ema_pbn') of `spec` lands."""
        epoch = self.protocol.epochs(spec.ratio)
        if weights.endswith("_pbn"):  # scripts/test.py --ckpt ... --eval_tag <weights>
            return self.run_dir(spec) / "eval" / f"epoch_{epoch}" / "val" / weights
        suffix = "_ema" if weights == "ema" else ""
        return self.run_dir(spec) / "eval" / f"eval_with_train{suffix}" / f"epoch_{epoch}" / "val"

    def precise_bn(self, spec: RunSpec, weights: str) -> Optional[Dict]:
        """Metrics of `weights` ('final' or 'ema') with BatchNorm statistics recomputed for them
        (`pcdet_trail.tools.precise_bn`, protocol.precise_bn_passes passes over the run's labelled frames), or
        None when the run's checkpoint is not here."""
        epoch = self.protocol.epochs(spec.ratio)
        source = self.run_dir(spec) / ("ckpt" if weights == "final" else "ema") / f"checkpoint_epoch_{epoch}.pth"
        tag = f"{weights}_pbn"
        result = self.eval_dir(spec, tag) / "result.txt"
        if not result.is_file():
            if not source.is_file():
                return None
            data = self.data_for(self.protocol.sim_seed, self.protocol.kitti_frames)
            sets = self.finetune_sets(spec, data)
            out = self.run_dir(spec) / "precise_bn" / weights / f"checkpoint_epoch_{epoch}.pth"
            log = self.run_dir(spec) / "precise_bn.log"
            run_logged([sys.executable, "-m", "pcdet_trail.tools.precise_bn", "--cfg_file", self.protocol.detector_cfg,
                        "--ckpt", source, "--out", out, "--passes", self.protocol.precise_bn_passes,
                        "--batch_size", self.protocol.batch, "--set", *sets], log, self.threads)
            run_logged([sys.executable, "scripts/test.py", "--cfg_file", self.protocol.detector_cfg, "--ckpt", out,
                        "--output_dir", self.run_dir(spec), "--eval_tag", tag, "--batch_size", self.protocol.batch,
                        "--workers", 0, "--set", *sets], log, self.threads)
        return moderate_maps(result.read_text())

    def run(self, spec: RunSpec) -> Optional[Dict]:
        """Train and evaluate `spec` unless its result file exists; returns its record, or None when another
        process holds the run (its folder's lock)."""
        if spec.protocol != self.protocol.name:
            raise ValueError(f"{spec.run_id}: protocol {spec.protocol}, runner of {self.protocol.name}")
        known = self.store.load(spec)
        if known is not None:
            self.check_fingerprint(spec, known)
            return known
        with run_lock(self.run_dir(spec)) as held:
            return self._run(spec) if held else None

    def check_fingerprint(self, spec: RunSpec, record: Dict) -> None:
        """A result of a self-supervised init counts only for the pre-training cfg it was made with."""
        current = self.inits.fingerprint(spec.init)
        if current is not None and record.get("init_fingerprint") != current:
            raise SystemExit(f"campaign: error: {self.store.path(spec)} was fine-tuned from a '{spec.init}' "
                             f"pre-training of another cfg (init_fingerprint {record.get('init_fingerprint')}, the "
                             f"shipped cfg gives {current}); move that result file aside (or restore the cfg) "
                             f"before running its plan again")

    def _run(self, spec: RunSpec) -> Dict:
        data = self.data_for(self.protocol.sim_seed, self.protocol.kitti_frames)
        init = self.inits.make(spec)
        args = self.train_args(spec, data, init)
        wall = 0.0
        code_file = self.run_dir(spec) / "code_version.txt"  # the code the training started with (kept on resume)
        if not code_file.is_file():
            code_file.parent.mkdir(parents=True, exist_ok=True)
            code_file.write_text(code_version() + "\n")
        if not (self.eval_dir(spec, "final") / "result.txt").is_file():
            wall = self.seeded_train(spec.nuisance_seed, args, self.run_dir(spec) / "run.log")
        record = self.record(spec, args, init, wall)
        record["code_version"] = code_file.read_text().strip()
        self.store.write(spec, record)
        return record

    def record(self, spec: RunSpec, args: List[str], init: Optional[Path], wall: float) -> Dict:
        metrics = {}
        for weights in ("final", "ema"):
            result = self.eval_dir(spec, weights) / "result.txt"
            if result.is_file():
                metrics[weights] = moderate_maps(result.read_text())
                if self.protocol.precise_bn_passes:
                    pbn = self.precise_bn(spec, weights)
                    if pbn is not None:
                        metrics[f"{weights}_pbn"] = pbn
                if self.bootstrap:
                    metrics[weights]["bootstrap"] = stats.val_bootstrap(
                        self.eval_dir(spec, weights) / "result.pkl",
                        self.data_for(self.protocol.sim_seed, self.protocol.kitti_frames), self.bootstrap)
        self.add_ap_by_iou(spec, metrics)
        self.add_car_errors(spec, metrics)
        if "final" not in metrics:
            raise SystemExit(f"campaign: error: {spec.run_id}: no {self.eval_dir(spec, 'final')}/result.txt after "
                             f"training (see {self.run_dir(spec) / 'run.log'})")
        command = ["python", *SEEDED_TRAIN, str(spec.nuisance_seed), "--", *[_portable(a, self.work) for a in args]]
        fit = self.train_loss_end(spec)
        return {"schema": SCHEMA, "run_id": spec.run_id, "protocol": spec.protocol,
                "protocol_settings": self.protocol.as_dict(), "init": spec.init, "ratio": spec.ratio,
                "subset_seed": spec.subset_seed, "nuisance_seed": spec.nuisance_seed,
                "init_checkpoint": None if init is None else {"file": _portable(str(init), self.work),
                                                              "sha256": _sha256(init)},
                "init_fingerprint": self.inits.fingerprint(spec.init),
                **({"init_cost": self.inits.cost(spec.init)} if self.inits.cost(spec.init) else {}),
                "labelled_frames": self.protocol.labelled_frames(spec.ratio), "metrics": metrics,
                **({"train_loss_end": fit} if fit is not None else {}),
                "command": cmd_text(command), "threads": self.threads,
                "cfg_sha256": cfg_sha256(args), "wall_s": round(wall, 1),
                "finished": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), **machine_facts()}


    def add_ap_by_iou(self, spec: RunSpec, metrics: Dict) -> bool:
        """metrics[w]['ap_by_iou'] (`endpoints.ap_by_iou`) for each evaluation whose predictions are here and that
        lacks it; True when one was added."""
        from benchmarks.campaign.endpoints import ap_by_iou

        changed = False
        for weights, m in metrics.items():
            pkl = self.eval_dir(spec, weights) / "result.pkl" if weights in ("final", "ema", "final_pbn",
                                                                             "ema_pbn") else None
            if pkl is None or "ap_by_iou" in m or not pkl.is_file():
                continue
            m["ap_by_iou"] = ap_by_iou(pkl, self.data_for(self.protocol.sim_seed, self.protocol.kitti_frames))
            changed = True
        return changed

    def add_car_errors(self, spec: RunSpec, metrics: Dict) -> bool:
        """metrics[w]['car_errors'] (`endpoints.car_errors`: where the Car boxes go wrong) for each evaluation whose
        predictions are here and that lacks it; True when one was added."""
        from benchmarks.campaign.endpoints import car_errors

        changed = False
        for weights, m in metrics.items():
            if weights not in ("final", "ema", "final_pbn", "ema_pbn") or "car_errors" in m:
                continue
            pkl = self.eval_dir(spec, weights) / "result.pkl"
            if pkl.is_file():
                m["car_errors"] = car_errors(pkl, self.data_for(self.protocol.sim_seed, self.protocol.kitti_frames))
                changed = True
        return changed

    def train_loss_end(self, spec: RunSpec) -> Optional[float]:
        """The mean training loss over the last 10 % of the run's steps (`train/loss` of its scalars file): how
        far the optimisation got, beside how well it detects. None when the run's scalars are not here."""
        from pcdet_trail.engine.tb_logger import read_scalars

        path = self.run_dir(spec) / "tensorboard" / "scalars.jsonl"
        if not path.is_file():
            return None
        losses = [value for _, value in read_scalars(path).get("train/loss", [])]
        if not losses:
            return None
        tail = losses[-max(1, len(losses) // 10):]
        return round(sum(tail) / len(tail), 4)


@contextlib.contextmanager
def run_lock(run_dir: Path):
    """An exclusive, non-blocking lock on `run_dir/.lock`: yields whether this process holds it (always True
    where fcntl is missing)."""
    try:
        import fcntl
    except ImportError:
        yield True
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / ".lock", "a+") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def cfg_sha256(train_args: List[str]) -> str:
    """sha256 of the final cfg (the cfg file with every `--set` merged), paths to the data left out."""
    import yaml
    from easydict import EasyDict

    from pcdet_trail.config import cfg_from_list, cfg_from_yaml_file

    cfg = cfg_from_yaml_file(train_args[train_args.index("--cfg_file") + 1], EasyDict())
    sets = train_args[train_args.index("--set") + 1:]
    cfg_from_list(sets, cfg)
    cfg.DATA_CONFIG.DATA_PATH = Path(str(cfg.DATA_CONFIG.DATA_PATH)).name

    def plain(v):
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v

    return hashlib.sha256(yaml.safe_dump(plain(cfg), sort_keys=True).encode()).hexdigest()


def _portable(arg: str, work: Path) -> str:
    """A path under the work folder as `<work>/...`, so records of two machines compare."""
    return arg.replace(str(work), "<work>") if isinstance(arg, str) else arg


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def runner_for(protocol_name: str, work: Path, store: ResultStore, threads: int = 1, bootstrap: int = 0) -> Runner:
    return Runner(get_protocol(protocol_name), work, store, threads, bootstrap)
