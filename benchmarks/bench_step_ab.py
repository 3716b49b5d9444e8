"""Training-step time of this checkout against a pinned commit, measured in one run (issue 36 item 2).

    python benchmarks/bench_step_ab.py [--ref 7dfb9ea] [--jobs second trail pointrcnn] [--precision fp32 bf16]
        [--rounds 3] [--steps 4] [--threads 1] [--json benchmarks/results/step_ab.json]

The pinned commit is unpacked (`git archive`) into a temporary folder; each (code, job, precision) cell is then
timed by a fresh worker process that imports that code only (its `pcdet_trail` and cfgs), builds the job's model,
optimizer and batches on one simulated set (simulator seed 0, shared by both codes), runs one warm-up step and
`--steps` timed ones. Cells alternate round by round (ref, ours, ref, ours, ...), so slow drifts of the machine's
load fall on both. The table gives the median over all timed steps of
* CPU ms per step (`time.process_time` of the worker: at one thread it counts the time this step computed, so it
  is far less moved than wall time by other jobs on the cores; memory bandwidth shared with them still moves it),
* wall ms per step,
and the speed-up ref / ours of each. bf16 is the engine's `--use_amp` path (autocast of backbone_3d and
backbone_2d, `pcdet_trail/engine/amp.py`); on a CPU without AVX512-BF16 or AMX it is oneDNN's emulation and the
header says so.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Dict, List, Sequence

REPO = Path(__file__).resolve().parents[1]
DEFAULT_REF = "7dfb9ea"  # main at the start of 2026-12-24's last session: before the fused head and pad fold
JOBS = {"second": ("cfgs/kitti_models/second_tiny.yaml", 2),
        "pointrcnn": ("cfgs/kitti_models/pointrcnn_tiny.yaml", 2),
        "trail": ("cfgs/trail_models/second_tiny_kitti.yaml", 1)}


def unpack(ref: str, out: Path) -> Path:
    """The tree of commit `ref` under `out` (no .git): code the worker can import."""
    out.mkdir(parents=True, exist_ok=True)
    try:
        blob = subprocess.run(["git", "-C", str(REPO), "archive", "--format=tar", ref], check=True,
                              capture_output=True).stdout
    except subprocess.CalledProcessError as e:
        raise SystemExit(f"bench_step_ab: error: cannot unpack commit {ref!r}: {e.stderr.decode().strip()}")
    tar = out / "ref.tar"
    tar.write_bytes(blob)
    with tarfile.open(tar) as t:
        t.extractall(out, filter="data")
    tar.unlink()
    return out


WORKER = r'''
import contextlib, json, sys, time
code, cfg_file, batch, data, precision, steps, threads = sys.argv[1:8]
sys.path.insert(0, code)
import torch
torch.set_num_threads(int(threads))
try:  # what scripts/train.py does at its start (trees before 2026-12-25 have no such module)
    from pcdet_trail.utils.malloc_tuning import tune_malloc
    tune_malloc()
except ImportError:
    pass
from easydict import EasyDict
from pcdet_trail.config import cfg_from_list, cfg_from_yaml_file
from pcdet_trail.datasets import build_dataloader
from pcdet_trail.engine.amp import autocast_regions
from pcdet_trail.engine.optimization import build_optimizer
from pcdet_trail.models import build_network, load_data_to_device
from pcdet_trail.utils.common_utils import set_random_seed
cfg = cfg_from_yaml_file(code + "/" + cfg_file, EasyDict())
cfg_from_list(["DATA_CONFIG.DATA_PATH", data], cfg)
set_random_seed(0)
_, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, int(batch), dist=False, workers=0, seed=0,
                                training=True)
model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), loader.dataset)
model.train()
optimizer = build_optimizer(model, cfg.OPTIMIZATION)
batches, it = [], iter(loader)
while len(batches) < int(steps) + 1:
    try:
        batches.append(next(it))
    except StopIteration:
        it = iter(loader)
def autocast():
    if precision == "bf16":
        return autocast_regions(model, "cpu", torch.bfloat16)
    return contextlib.nullcontext()
cpu, wall = [], []
for i, b in enumerate(batches):
    b = dict(b)
    load_data_to_device(b, torch.device("cpu"))
    c0, w0 = time.process_time(), time.perf_counter()
    optimizer.zero_grad(set_to_none=True)
    with autocast():
        ret, _, _ = model(b)
        loss = ret["loss"].mean()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.OPTIMIZATION.GRAD_NORM_CLIP)
    optimizer.step()
    model.update_global_step()
    if i > 0:  # the first step warms caches and compiles kernels
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
print("STEP_TIMES " + json.dumps({"cpu": cpu, "wall": wall}))
'''


def time_cell(code: Path, job: str, data: Path, precision: str, steps: int, threads: int) -> Dict[str, List[float]]:
    cfg_file, batch = JOBS[job]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), PYTHONPATH=str(code))
    proc = subprocess.run([sys.executable, "-c", WORKER, str(code), cfg_file, str(batch), str(data), precision,
                           str(steps), str(threads)], cwd=str(code), env=env, capture_output=True, text=True)
    line = next((x for x in proc.stdout.splitlines() if x.startswith("STEP_TIMES ")), None)
    if proc.returncode != 0 or line is None:
        raise SystemExit(f"bench_step_ab: error: the {job} / {precision} worker on {code} failed:\n"
                         f"{proc.stderr[-3000:]}")
    return json.loads(line.split(" ", 1)[1])


def run(ref: str, jobs: Sequence[str], precisions: Sequence[str], rounds: int, steps: int, threads: int,
        work: Path) -> Dict:
    ref_code = unpack(ref, work / "ref")
    from benchmarks.profile_step import simulated  # data only: both codes read the same frames

    data = simulated(work / "kitti", 16)
    codes = {"ref": ref_code, "ours": REPO}
    times = {(c, j, p): {"cpu": [], "wall": []} for c in codes for j in jobs for p in precisions}
    for r in range(rounds):
        for j in jobs:
            for p in precisions:
                for c in (("ref", "ours") if r % 2 == 0 else ("ours", "ref")):
                    t = time_cell(codes[c], j, data, p, steps, threads)
                    times[(c, j, p)]["cpu"] += t["cpu"]
                    times[(c, j, p)]["wall"] += t["wall"]
                    print(f"[bench_step_ab] round {r + 1}/{rounds} {j} {p} {c}: "
                          f"{1000 * statistics.median(t['cpu']):.0f} ms CPU per step", flush=True)
    rows = []
    for j in jobs:
        for p in precisions:
            med = {c: {k: 1000 * statistics.median(times[(c, j, p)][k]) for k in ("cpu", "wall")} for c in codes}
            rows.append({"job": j, "precision": p, "ref_cpu_ms": med["ref"]["cpu"], "ours_cpu_ms": med["ours"]["cpu"],
                         "ref_wall_ms": med["ref"]["wall"], "ours_wall_ms": med["ours"]["wall"],
                         "steps": len(times[("ours", j, p)]["cpu"])})
    # the fp32 reference of each job in this run: bf16 against it too
    from benchmarks.campaign.runner import machine_facts
    return {"ref": ref, "ours": _head(), "threads": threads, "machine": machine_facts(), "rows": rows}


def _head() -> str:
    out = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    return out.stdout.strip() + ("+uncommitted" if dirty else "")


def table(result: Dict) -> str:
    m = result["machine"]
    lines = [f"Step time, {result['ours']} against {result['ref']} (same run, alternated), {result['threads']} "
             f"thread(s), {m['cpu']} [{', '.join(m['cpu_flags']) or 'no avx2'}], torch {m['torch']}:", "",
             "| job | precision | ref CPU ms | ours CPU ms | speed-up (CPU) | ref wall ms | ours wall ms | "
             "speed-up (wall) | ours vs ref fp32 (CPU) |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    fp32 = {r["job"]: r["ref_cpu_ms"] for r in result["rows"] if r["precision"] == "fp32"}
    for r in result["rows"]:
        base = fp32.get(r["job"])
        lines.append(f"| {r['job']} | {r['precision']} | {r['ref_cpu_ms']:.0f} | {r['ours_cpu_ms']:.0f} | "
                     f"{r['ref_cpu_ms'] / r['ours_cpu_ms']:.2f}x | {r['ref_wall_ms']:.0f} | {r['ours_wall_ms']:.0f} | "
                     f"{r['ref_wall_ms'] / r['ours_wall_ms']:.2f}x | "
                     + (f"{base / r['ours_cpu_ms']:.2f}x" if base else "n/a") + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ref", default=DEFAULT_REF, help="the pinned commit to compare with")
    p.add_argument("--jobs", nargs="+", default=["second", "trail", "pointrcnn"], choices=sorted(JOBS))
    p.add_argument("--precision", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--steps", type=int, default=4, help="timed steps per worker (one warm-up step before them)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--work_dir", default=None)
    p.add_argument("--json", default=None, help="also write the result here (temp file, then rename)")
    args = p.parse_args(argv)
    sys.path.insert(0, str(REPO))
    work = Path(args.work_dir or tempfile.mkdtemp(prefix="bench_step_ab_"))
    start = time.time()
    result = run(args.ref, args.jobs, args.precision, args.rounds, args.steps, args.threads, work)
    result["wall_s"] = time.time() - start
    print("\n" + table(result))
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix(".tmp")
        tmp.write_text(json.dumps(result, indent=1) + "\n")
        tmp.replace(out)


if __name__ == "__main__":
    main()
