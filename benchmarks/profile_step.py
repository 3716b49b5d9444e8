"""Where a training step's time goes, per module and per op, forward and backward (issue 36 item 1).

    python benchmarks/profile_step.py --job second [--steps 10] [--warmup 3] [--threads 1] [--precision fp32|bf16]
    python benchmarks/profile_step.py --job pointrcnn | trail [--json out.json]

Jobs: `second` (SECOND-tiny fine-tuning, `cfgs/kitti_models/second_tiny.yaml`, batch 2), `pointrcnn`
(PointRCNN-tiny, `cfgs/kitti_models/pointrcnn_tiny.yaml`, batch 2), `trail` (TraIL-Det pre-training,
`cfgs/trail_models/second_tiny_kitti.yaml`, one scene = two views). Each runs on simulated KITTI frames (simulator
seed 0) made once under `--work_dir`. The batches are loaded before timing (the data time is timed apart), then
`--warmup` steps run untimed and `--steps` steps run under `torch.profiler` with three phases marked: forward,
backward, optimizer (clip + step). Printed:

* phases: median ms per step of data loading (`workers=0`, timed apart), forward, backward, optimizer;
* modules: median forward ms per step of each top-level module of the detector (`module_list`), timed by hooks;
* ops: the `--top` ops by self CPU time per phase, as a share of the phase.

`--precision bf16` runs the forward under the engine's autocast regions (`pcdet_trail/engine/amp.py`: bf16 in
backbone_3d / backbone_2d); on a CPU without bf16 instructions that is oneDNN's emulation and says nothing about
bf16 speed on AMX / AVX512-BF16 (the header prints which). Timings are wall-clock at `--threads` threads: other load
on the machine shows up in them, the shares much less.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Dict, List, Tuple

import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

JOBS = {"second": ("cfgs/kitti_models/second_tiny.yaml", 2),
        "pointrcnn": ("cfgs/kitti_models/pointrcnn_tiny.yaml", 2),
        "trail": ("cfgs/trail_models/second_tiny_kitti.yaml", 1)}
PHASES = ("forward", "backward", "optimizer")


def simulated(root: Path, frames: int, data_format: str = "kitti") -> Path:
    """A simulated set (simulator seed 0) at `root`, made once."""
    if not any(root.glob("*infos_train*.pkl")) and not any(root.glob("*/*infos_train*.pkl")):
        extra = ["--frames_per_sequence", str(max(1, frames // 2))] if data_format == "waymo" else []
        subprocess.run([sys.executable, "-m", "pcdet_trail.datasets.synthetic", "--out", str(root), "--format",
                        data_format, "--frames", str(frames), "--seed", "0", "--create_infos", *extra], cwd=REPO,
                       check=True, capture_output=True)
    return root


def build(job: str, data: Path, sets: List[str] = ()):
    """(model in train mode, optimizer, dataloader with workers=0, cfg) of `job` on `data` (`sets`: --set pairs)."""
    cfg_file, batch = JOBS[job]
    return build_cfg(cfg_file, batch, data, sets)


def build_cfg(cfg_file: str, batch: int, data: Path, sets: List[str] = (), training: bool = True):
    """(model, optimizer, dataloader with workers=0, cfg) of any cfg on `data`, the model in train mode."""
    from easydict import EasyDict

    from pcdet_trail.config import cfg_from_list, cfg_from_yaml_file
    from pcdet_trail.datasets import build_dataloader
    from pcdet_trail.engine.optimization import build_optimizer
    from pcdet_trail.models import build_network
    from pcdet_trail.utils.common_utils import set_random_seed

    cfg = cfg_from_yaml_file(str(REPO / cfg_file), EasyDict())
    cfg_from_list(["DATA_CONFIG.DATA_PATH", str(data), *sets], cfg)
    set_random_seed(0)
    dataset, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch, dist=False, workers=0, seed=0,
                                          training=training)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    model.train()
    return model, build_optimizer(model, cfg.OPTIMIZATION), loader, cfg


def load_batches(loader, count: int) -> Tuple[List[Dict], List[float]]:
    """`count` batches (the loader cycled) and the seconds each took to load."""
    batches, times, it = [], [], iter(loader)
    while len(batches) < count:
        start = time.perf_counter()
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            continue
        times.append(time.perf_counter() - start)
        batches.append(batch)
    return batches, times


class ModuleTimer:
    """Forward wall time of each top-level module, per step (hooks on `model.module_list`)."""

    def __init__(self, model: torch.nn.Module):
        self.totals: Dict[str, float] = defaultdict(float)
        self.per_step: Dict[str, List[float]] = defaultdict(list)
        self._start: Dict[str, float] = {}
        self.handles = []
        for module in model.module_list:
            name = type(module).__name__
            self.handles.append(module.register_forward_pre_hook(self._pre(name)))
            self.handles.append(module.register_forward_hook(self._post(name)))

    def _pre(self, name):
        def hook(module, args):
            self._start[name] = time.perf_counter()
        return hook

    def _post(self, name):
        def hook(module, args, output):
            self.totals[name] += time.perf_counter() - self._start.pop(name)
        return hook

    def end_step(self) -> None:
        for name, total in self.totals.items():
            self.per_step[name].append(total)
        self.totals = defaultdict(float)

    def medians_ms(self) -> Dict[str, float]:
        return {name: 1000 * statistics.median(v) for name, v in self.per_step.items()}


def train_step(model, optimizer, batch: Dict, cfg, autocast, timer: Dict[str, List[float]]) -> None:
    from torch.profiler import record_function

    from pcdet_trail.models import load_data_to_device

    batch = dict(batch)
    load_data_to_device(batch, torch.device("cpu"))
    optimizer.zero_grad(set_to_none=True)
    marks = [time.perf_counter()]
    with record_function("forward"), autocast(model):
        ret, _, _ = model(batch)
        loss = ret["loss"].mean()
    marks.append(time.perf_counter())
    with record_function("backward"):
        loss.backward()
    marks.append(time.perf_counter())
    with record_function("optimizer"):
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.OPTIMIZATION.GRAD_NORM_CLIP)
        optimizer.step()
    marks.append(time.perf_counter())
    for phase, a, b in zip(PHASES, marks, marks[1:]):
        timer[phase].append(b - a)
    model.update_global_step()


def op_shares(prof, top: int) -> Dict[str, List[Tuple[str, float, float]]]:
    """Per phase: the `top` ops by self CPU time as (name, ms per step, share of the phase's self time)."""
    events = list(prof.events())
    ranges = {p: [(e.time_range.start, e.time_range.end) for e in events if e.name == p] for p in PHASES}
    steps = max(1, len(ranges["forward"]))
    per_phase: Dict[str, Dict[str, float]] = {p: defaultdict(float) for p in PHASES}
    for e in events:
        if e.name in PHASES:
            continue
        start = e.time_range.start
        for phase, spans in ranges.items():
            if any(a <= start < b for a, b in spans):
                per_phase[phase][e.name] += e.self_cpu_time_total
                break
    out = {}
    for phase, by_op in per_phase.items():
        total = sum(by_op.values()) or 1.0
        ranked = sorted(by_op.items(), key=lambda kv: -kv[1])[:top]
        out[phase] = [(name, us / 1000 / steps, us / total) for name, us in ranked]
    return out


def profile(args) -> Dict:
    from pcdet_trail.engine.amp import autocast_regions, resolve_amp
    from pcdet_trail.utils.cpu_features import bf16_support

    from pcdet_trail.utils.malloc_tuning import tune_malloc

    torch.set_num_threads(args.threads)
    tune_malloc()  # as scripts/train.py does (PCDET_TRAIL_MALLOC_TUNING=0: glibc's defaults)
    work = Path(args.work_dir or tempfile.mkdtemp(prefix="profile_step_"))
    data = simulated(work / "kitti", args.frames)
    model, optimizer, loader, cfg = build(args.job, data, args.set)
    batches, load_times = load_batches(loader, args.warmup + args.steps)
    if args.precision == "bf16":
        policy = resolve_amp(torch.device("cpu"), True, force_bf16=True)

        def autocast(m):
            return autocast_regions(m, "cpu", policy.dtype)
    else:
        policy = None

        def autocast(m):
            return _null()
    timer: Dict[str, List[float]] = defaultdict(list)
    for batch in batches[:args.warmup]:
        train_step(model, optimizer, batch, cfg, autocast, timer)
    timer.clear()
    modules = ModuleTimer(model)
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        for batch in batches[args.warmup:]:
            train_step(model, optimizer, batch, cfg, autocast, timer)
            modules.end_step()
    support = bf16_support()
    return {"job": args.job, "cfg": JOBS[args.job][0], "set": list(args.set), "batch": JOBS[args.job][1], "threads": args.threads,
            "precision": args.precision, "bf16_native": support.supported,
            "amp": None if policy is None else policy.reason, "steps": args.steps, "torch": torch.__version__,
            "phases_ms": {"data": 1000 * statistics.median(load_times),
                          **{p: 1000 * statistics.median(timer[p]) for p in PHASES}},
            "modules_ms": modules.medians_ms(), "ops": op_shares(prof, args.top)}


class _null:
    def __enter__(self):
        return None

    def __exit__(self, *exc):
        return False


def print_report(r: Dict) -> None:
    native = "native bf16" if r["bf16_native"] else "no bf16 instructions: bf16 is emulated"
    sets = f" --set {' '.join(r['set'])}" if r["set"] else ""
    print(f"\n{r['job']} ({r['cfg']}{sets}, batch {r['batch']}), {r['precision']}, {r['threads']} thread(s), "
          f"{r['steps']} profiled steps, torch {r['torch']} ({native})\n")
    ph = r["phases_ms"]
    step = sum(ph[p] for p in PHASES)
    print("| phase | ms per step (median) | share of the step |\n|---|---:|---:|")
    for p in PHASES:
        print(f"| {p} | {ph[p]:.0f} | {ph[p] / step:.0%} |")
    print(f"| step (forward + backward + optimizer) | {step:.0f} | 100% |")
    print(f"| data (loading apart, workers=0) | {ph['data']:.0f} | — |\n")
    print("| module (forward) | ms per step | share of the forward |\n|---|---:|---:|")
    for name, ms in sorted(r["modules_ms"].items(), key=lambda kv: -kv[1]):
        print(f"| {name} | {ms:.0f} | {ms / ph['forward']:.0%} |")
    rest = ph["forward"] - sum(r["modules_ms"].values())  # e.g. TrailPretrain's own head, the losses
    print(f"| (outside module_list: the detector's own code, losses) | {rest:.0f} | {rest / ph['forward']:.0%} |")
    for phase in PHASES:
        print(f"\n| op ({phase}) | self ms per step | share of the phase's self time |\n|---|---:|---:|")
        for name, ms, share in r["ops"][phase]:
            print(f"| `{name}` | {ms:.1f} | {share:.1%} |")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--job", choices=sorted(JOBS), default="second")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    p.add_argument("--frames", type=int, default=24, help="simulated frames (half train)")
    p.add_argument("--top", type=int, default=12)
    p.add_argument("--work_dir", default=None, help="the simulated frames (kept and reused)")
    p.add_argument("--json", default=None, help="also write the numbers here")
    p.add_argument("--set", nargs="+", default=[], metavar="KEY VALUE", help="cfg overrides, as train.py's --set")
    args = p.parse_args(argv)
    if args.steps < 1 or args.warmup < 0:
        p.error("--steps must be >= 1 and --warmup >= 0")
    result = profile(args)
    print_report(result)
    if args.json:
        out = Path(args.json)
        tmp = out.with_suffix(out.suffix + ".tmp")
        tmp.write_text(json.dumps(result, indent=1) + "\n")
        tmp.replace(out)


if __name__ == "__main__":
    main()
