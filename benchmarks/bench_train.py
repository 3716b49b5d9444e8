"""Training throughput of the engine: SECOND fine-tuning on simulated KITTI frames, 2 CPU threads.

    python benchmarks/bench_train.py [--threads 2] [--frames 12] [--iters 6] [--workers 1 2] [--cfg CFG]

For each dataloader worker count: build the dataloader (`build_dataloader`, the cfg's full augmentation incl.
gt_sampling), SECOND from the cfg (cfgs/kitti_models/second_tiny.yaml), load a "pre-trained" checkpoint with
`load_params_from_file` (fine-tuning starts from one; the per-iteration cost is the same as from scratch),
then time `--iters` iterations of
* ours: the engine's `train_one_epoch` (scheduler step, AMP context, NaN check, grad clip, progress bar,
  TensorBoard scalars), and
* reference: a bare loop over the same loader (forward, backward, clip, step) with nothing else,
and report iterations per second (median per-iteration time), the ratio, and the data-loading share (time
waiting for the next batch / iteration time). The first iteration of each run (worker start-up, lazy
caches) is left out of the medians. TraIL pre-training is not implemented yet: its row says so.
"""
import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List, Tuple

import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from easydict import EasyDict  # noqa: E402

from pcdet_trail.config import cfg_from_list, cfg_from_yaml_file  # noqa: E402
from pcdet_trail.datasets import build_dataloader  # noqa: E402
from pcdet_trail.engine.optimization import build_optimizer, build_scheduler  # noqa: E402
from pcdet_trail.engine.tb_logger import create_summary_writer  # noqa: E402
from pcdet_trail.engine.train_utils import TrainStats, train_one_epoch  # noqa: E402
from pcdet_trail.models import build_network, model_fn_decorator  # noqa: E402
from pcdet_trail.utils.checkpoint import checkpoint_state, save_checkpoint  # noqa: E402
from pcdet_trail.utils.common_utils import create_logger, set_random_seed  # noqa: E402


def simulate(data_dir: Path, frames: int, seed: int) -> None:
    cmd = [sys.executable, "-m", "pcdet_trail.datasets.synthetic", "--out", str(data_dir), "--format", "kitti",
           "--frames", str(frames), "--seed", str(seed), "--create_infos"]
    subprocess.run(cmd, cwd=REPO_ROOT, check=True, capture_output=True)


def load_cfg(cfg_file: str, data_dir: Path, batch_size: int) -> EasyDict:
    cfg = cfg_from_yaml_file(cfg_file, EasyDict())
    cfg_from_list(["DATA_CONFIG.DATA_PATH", str(data_dir), "OPTIMIZATION.BATCH_SIZE_PER_GPU", str(batch_size)], cfg)
    return cfg


def build(cfg: EasyDict, workers: int, pretrained: Path, logger):
    set_random_seed(0)
    dataset, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, cfg.OPTIMIZATION.BATCH_SIZE_PER_GPU,
                                          dist=False, workers=workers, seed=0, training=True, logger=logger)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    if not pretrained.exists():
        save_checkpoint(checkpoint_state(model), pretrained.with_suffix(""))
    model.load_params_from_file(str(pretrained), logger=logger, to_cpu=True)
    model.train()
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    return loader, model, optimizer


def time_engine(cfg, loader, model, optimizer, iters: int, tb_dir: Path) -> Tuple[List[float], List[float], float]:
    """(iteration times, data waits, main-process CPU seconds per iteration) of train_one_epoch."""
    scheduler, _ = build_scheduler(optimizer, iters, 1, -1, cfg.OPTIMIZATION)
    stats = TrainStats()
    cpu_start = time.process_time()
    with create_summary_writer(tb_dir) as tb_log:
        train_one_epoch(model, optimizer, loader, model_fn_decorator(), scheduler, 0, cfg.OPTIMIZATION, rank=0,
                        tbar=None, total_it_each_epoch=iters, tb_log=tb_log, stats=stats, total_epochs=1)
    cpu = (time.process_time() - cpu_start) / iters
    return stats.batch_times[1:], stats.data_times[1:], cpu


def time_bare(cfg, loader, model, optimizer, iters: int) -> Tuple[List[float], List[float], float]:
    """The same quantities for a bare loop: forward, backward, clip, step."""
    model_func = model_fn_decorator()
    batch_times, data_times = [], []
    cpu_start = time.process_time()
    batches = iter(loader)
    end = time.time()
    for _ in range(iters):
        batch = next(batches)
        got = time.time()
        optimizer.zero_grad()
        loss, _, _ = model_func(model, batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.OPTIMIZATION.GRAD_NORM_CLIP)
        optimizer.step()
        now = time.time()
        data_times.append(got - end)
        batch_times.append(now - end)
        end = now
    return batch_times[1:], data_times[1:], (time.process_time() - cpu_start) / iters


def time_loading_alone(cfg, iters: int, logger) -> float:
    """Median seconds to load, augment, voxelize and collate one batch in the main process (workers=0)."""
    set_random_seed(0)
    _, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, cfg.OPTIMIZATION.BATCH_SIZE_PER_GPU,
                                    dist=False, workers=0, seed=0, training=True, logger=logger)
    times, batches = [], iter(loader)
    for _ in range(min(iters, len(loader))):
        start = time.time()
        next(batches)
        times.append(time.time() - start)
    return statistics.median(times)


def summarize(batch_times: List[float], data_times: List[float], cpu_per_it: float) -> Dict[str, float]:
    median = statistics.median(batch_times)
    return {"it_s": 1.0 / median, "median_s": median, "data_share": sum(data_times) / sum(batch_times),
            "cpu_s": cpu_per_it}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--frames", type=int, default=12, help="simulated labelled frames (half are train)")
    parser.add_argument("--iters", type=int, default=6, help="timed iterations per run (first one dropped)")
    parser.add_argument("--batch_size", type=int, default=2)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--cfg", default="cfgs/kitti_models/second_tiny.yaml")
    parser.add_argument("--work_dir", default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    logger = create_logger()
    logger.setLevel("WARNING")
    work = Path(args.work_dir or tempfile.mkdtemp(prefix="bench_train_"))
    data_dir = work / "kitti"
    if not (data_dir / "kitti_infos_train.pkl").exists():
        simulate(data_dir, args.frames, seed=0)
    cfg = load_cfg(args.cfg, data_dir, args.batch_size)
    rows = []
    for workers in args.workers:
        loader, model, optimizer = build(cfg, workers, work / "pretrained.pth", logger)
        iters = min(args.iters, len(loader))
        ours = summarize(*time_engine(cfg, loader, model, optimizer, iters, work / f"tb_{workers}"))
        loader, model, optimizer = build(cfg, workers, work / "pretrained.pth", logger)
        ref = summarize(*time_bare(cfg, loader, model, optimizer, iters))
        rows.append((f"SECOND fine-tuning ({Path(args.cfg).stem}, batch {args.batch_size})", workers, ours, ref))
    load_s = time_loading_alone(cfg, args.iters, logger)
    print_table(rows, iters, args.batch_size, load_s)


def print_table(rows: list, iters: int, batch_size: int, load_s: float) -> None:
    print(f"\ntorch {torch.__version__}, {torch.get_num_threads()} threads, {iters - 1} timed iterations per run "
          f"(median), simulated KITTI frames\n")
    header = (f"| {'job':44} | workers | ours it/s | bare loop it/s | ratio (ours/ref time) | "
              f"data share ours | data share ref | CPU s/it ours | CPU s/it ref |")
    print(header)
    print("|" + "|".join("-" * (len(c)) for c in header.split("|")[1:-1]) + "|")
    for job, workers, ours, ref in rows:
        print(f"| {job:44} | {workers:7d} | {ours['it_s']:9.3f} | {ref['it_s']:14.3f} | "
              f"{ours['median_s'] / ref['median_s']:21.2f} | {ours['data_share']:15.1%} | {ref['data_share']:14.1%} | "
              f"{ours['cpu_s']:13.2f} | {ref['cpu_s']:12.2f} |")
    print(f"| {'TraIL pre-training':44} | {'-':>7} | n/a (not implemented yet) |")
    print("\n(CPU s/it: CPU time of the training process per iteration, dataloader workers excluded; "
          "less sensitive than wall time to other load on the machine.)")
    print(f"loading one batch of {batch_size} in the main process (workers=0): {load_s:.2f} s (median)")
    print(f"load average at the end: {', '.join(f'{v:.1f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
