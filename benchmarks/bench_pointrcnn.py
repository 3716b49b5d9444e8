"""PointRCNN speed per KITTI-size frame, split per stage: ours vs OpenPCDet's own model code on our ops.

    python benchmarks/bench_pointrcnn.py [--openpcdet /path/to/OpenPCDet] [--points 16384] [--threads 2] [--repeats 2]

Both models are built from kitti_models/pointrcnn.yaml with the same random weights (OpenPCDet's imported as in
benchmarks/compare_openpcdet_pointrcnn.py: its model files, our `pcdet_trail.ops`) and get the same simulated
frame (`--points` points, batch 1). Timed, interleaved ours / theirs, best of `--repeats` after one warm-up:
* eval forward per stage: backbone (PointNet2MSG), point head (PointHeadBox), RoI head (proposal NMS, RoI point
  pooling, PointRCNNHead's PointNet++ and FC layers), post-processing (score threshold + NMS);
* train step per stage: the same forwards in train mode (the RoI head including proposal sampling), the loss,
  and backward.
Wall seconds and process CPU seconds (summed over threads; steadier on a shared machine) are printed.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import compare_openpcdet_pointrcnn as compare  # noqa: E402

STAGES = ['backbone', 'point head', 'RoI head', 'post-processing']


class StageClock:
    """Accumulates wall and CPU seconds per stage name."""

    def __init__(self) -> None:
        self.wall: Dict[str, float] = {}
        self.cpu: Dict[str, float] = {}

    def run(self, name: str, fn: Callable):
        wall, cpu = time.perf_counter(), time.process_time()
        out = fn()
        self.wall[name] = self.wall.get(name, 0.0) + time.perf_counter() - wall
        self.cpu[name] = self.cpu.get(name, 0.0) + time.process_time() - cpu
        return out


def eval_forward(model: torch.nn.Module, batch: dict, clock: StageClock) -> None:
    model.eval()
    batch = compare.clone_batch(batch)
    with torch.no_grad():
        for stage, module in zip(STAGES, model.module_list):
            batch = clock.run(stage, lambda: module(batch))
        clock.run('post-processing', lambda: model.post_processing(batch))


def train_step(model: torch.nn.Module, batch: dict, clock: StageClock, seed: int) -> None:
    model.train()
    model.zero_grad(set_to_none=True)
    np.random.seed(seed)
    torch.manual_seed(seed)
    batch = compare.clone_batch(batch)
    for stage, module in zip(STAGES, model.module_list):
        batch = clock.run(stage, lambda: module(batch))
    loss = clock.run('loss', lambda: model.get_training_loss()[0])
    clock.run('backward', loss.backward)


def best(clocks: List[StageClock], attr: str) -> Dict[str, float]:
    """Per stage, the value of the repeat with the smallest total."""
    totals = [sum(getattr(c, attr).values()) for c in clocks]
    chosen = getattr(clocks[int(np.argmin(totals))], attr)
    return dict(chosen, total=sum(chosen.values()))


def measure(models: Dict[str, torch.nn.Module], batch: dict, repeats: int, train: bool) -> Dict[str, Dict]:
    clocks: Dict[str, List[StageClock]] = {name: [] for name in models}
    for rep in range(repeats + 1):  # the first round warms up (numba compilation, allocator)
        for name, model in models.items():
            clock = StageClock()
            train_step(model, batch, clock, seed=rep) if train else eval_forward(model, batch, clock)
            if rep > 0:
                clocks[name].append(clock)
    return {name: {'wall': best(c, 'wall'), 'cpu': best(c, 'cpu')} for name, c in clocks.items()}


def print_table(title: str, results: Dict[str, Dict], stages: List[str]) -> Optional[str]:
    names = list(results)
    print(f'\n{title}')
    header = ' | '.join(f'{n} wall s | {n} cpu s' for n in names)
    print(f'| stage | {header} |' + (' ours / OpenPCDet (wall) |' if len(names) == 2 else ''))
    print('|---' * (1 + 2 * len(names) + (len(names) == 2)) + '|')
    for stage in stages + ['total']:
        cells = ' | '.join(f"{results[n]['wall'][stage]:.3f} | {results[n]['cpu'][stage]:.3f}" for n in names)
        ratio = (f" {results['ours']['wall'][stage] / max(results['OpenPCDet']['wall'][stage], 1e-9):.2f} |"
                 if len(names) == 2 else '')
        print(f'| {stage} | {cells} |{ratio}')
    ours = results['ours']['wall']
    slowest = max(stages, key=lambda s: ours[s])
    print(f'slowest stage (ours): {slowest} ({ours[slowest]:.3f} s of {ours["total"]:.3f} s)')
    return slowest


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--openpcdet', type=Path, default=os.environ.get('OPENPCDET_ROOT'),
                        help="OpenPCDet checkout for the reference column (default $OPENPCDET_ROOT; omit: ours only)")
    parser.add_argument('--cfg_file', type=Path, default=compare.OUR_CFG)
    parser.add_argument('--points', type=int, default=16384)
    parser.add_argument('--threads', type=int, default=2)
    parser.add_argument('--repeats', type=int, default=2)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--modes', nargs='+', default=['eval', 'train'], choices=['eval', 'train'])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = compare.load_cfg(args.cfg_file)
    batch = compare.make_batch(cfg, 1, args.points, args.seed)
    saved = compare.snapshot()
    try:
        if args.openpcdet:
            ours, theirs = compare.build_pair(cfg, compare.install_openpcdet(args.openpcdet.resolve()), args.seed)
            models = {'ours': ours, 'OpenPCDet': theirs}
        else:
            from pcdet_trail.models import build_network
            ours = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), compare.dataset_stub(cfg))
            compare.randomize_(ours, args.seed)
            models = {'ours': ours}
        print(f'PointRCNN ({args.cfg_file.name}), 1 frame x {args.points} points, {args.threads} threads, '
              f'best of {args.repeats}; torch {torch.__version__}, {os.cpu_count()} CPUs')
        if 'eval' in args.modes:
            print_table('eval forward', measure(models, batch, args.repeats, train=False), STAGES)
        if 'train' in args.modes:
            print_table('train step', measure(models, batch, args.repeats, train=True),
                        STAGES[:3] + ['loss', 'backward'])
    finally:
        compare.uninstall_openpcdet(saved)
    return 0


if __name__ == '__main__':
    sys.exit(main())
