"""PV-RCNN speed per KITTI-size frame, split by stage: pcdet-trail against OpenPCDet's own model code.

    python benchmarks/bench_pv_rcnn.py --openpcdet /path/to/OpenPCDet [--threads 2] [--repeats 3] [--points 20000]
        [--modes eval train]

Both models are built from OpenPCDet's kitti_models/pv_rcnn.yaml (ours through `build_network`, theirs from
the checkout's module files on our ops and the real spconv 2.3.8 CPU build, as in compare_openpcdet_pvrcnn.py)
with the same weights, and get the same synthetic LiDAR-like frame (`--points` points in the front 90
degrees, 15 cars; test voxel cap for eval, train cap for training). Stages (the module_list in order):
  backbone     MeanVFE + VoxelBackBone8x + HeightCompression + BaseBEVBackbone (sparse convs: ours vs spconv)
  rpn          AnchorHeadSingle (box decoding of the 211,200 anchors)
  keypoints    VoxelSetAbstraction (FPS of 2048 keypoints, 5 set abstractions, BEV interpolation)
  point head   PointHeadSimple (+ its targets in training)
  roi head     PVRCNNHead (proposal NMS, RoI sampling in training, RoI-grid pooling, FCs)
  post         post_processing (eval) / get_training_loss + backward (train)
Medians over `--repeats` runs after one warm-up, ours and OpenPCDet's interleaved; wall seconds and process
CPU seconds (all threads; steadier on a shared machine) are both printed. spconv's CPU rulebook is
racy with 2 threads (its outputs are then not exact; the timing still is its speed).
Without --openpcdet (or OPENPCDET_ROOT) only ours is timed.
"""
import argparse
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import compare_openpcdet_pvrcnn as compare  # noqa: E402

STAGES = {'MeanVFE': 'backbone', 'VoxelBackBone8x': 'backbone', 'HeightCompression': 'backbone',
          'BaseBEVBackbone': 'backbone', 'AnchorHeadSingle': 'rpn', 'VoxelSetAbstraction': 'keypoints',
          'PointHeadSimple': 'point head', 'PVRCNNHead': 'roi head'}
ORDER = ['backbone', 'rpn', 'keypoints', 'point head', 'roi head', 'post', 'total']
CLOCKS = {'wall': time.perf_counter, 'cpu': time.process_time}


def run_once(model: torch.nn.Module, batch: dict, train: bool) -> Dict[str, Dict[str, float]]:
    """{'wall': seconds per stage, 'cpu': process CPU seconds per stage} of one forward (eval: + post-processing;
    train: + loss and backward)."""
    times = {clock: dict.fromkeys(ORDER, 0.0) for clock in CLOCKS}
    data = compare.clone_batch(batch)
    model.train(train)

    def timed(stage: str, fn):
        start = {clock: CLOCKS[clock]() for clock in CLOCKS}
        out = fn()
        for clock in CLOCKS:
            times[clock][stage] += CLOCKS[clock]() - start[clock]
        return out

    with torch.set_grad_enabled(train):
        for module in model.module_list:
            data = timed(STAGES.get(type(module).__name__, type(module).__name__), lambda: module(data))
        if train:
            model.zero_grad(set_to_none=True)
            timed('post', lambda: model.get_training_loss()[0].backward())
        else:
            timed('post', lambda: model.post_processing(data))
    for clock in CLOCKS:
        times[clock]['total'] = sum(v for k, v in times[clock].items() if k != 'total')
    return times


def bench(models: Dict[str, torch.nn.Module], batch: dict, train: bool,
          repeats: int) -> Dict[str, Dict[str, Dict[str, float]]]:
    """{model: {clock: {stage: median seconds}}} over `repeats` runs after one warm-up, models interleaved."""
    samples: Dict[str, List[Dict[str, Dict[str, float]]]] = {name: [] for name in models}
    for name, model in models.items():  # warm-up (numba compilation, allocator)
        run_once(model, batch, train)
    for _ in range(repeats):
        for name, model in models.items():
            np.random.seed(0), torch.manual_seed(0)
            samples[name].append(run_once(model, batch, train))
    return {name: {clock: {k: statistics.median(s[clock][k] for s in runs) for k in ORDER} for clock in CLOCKS}
            for name, runs in samples.items()}


def print_table(title: str, result: Dict[str, Dict[str, Dict[str, float]]]) -> None:
    names = list(result)
    print(f'\n{title}')
    header = ' | '.join(f'{n} wall s | {n} cpu s' for n in names)
    print(f'| stage | {header} |' + (' ours / OpenPCDet (wall) | ours / OpenPCDet (cpu) |' if len(names) == 2 else ''))
    print('|---' * (1 + 2 * len(names) + 2 * (len(names) == 2)) + '|')
    for stage in ORDER:
        cells = ' | '.join(f"{result[n]['wall'][stage]:.3f} | {result[n]['cpu'][stage]:.3f}" for n in names)
        ratios = ''
        if len(names) == 2:
            ratios = ''.join(f" {result['ours'][c][stage] / max(result['OpenPCDet'][c][stage], 1e-9):.2f} |"
                             for c in ('wall', 'cpu'))
        print(f'| {stage} | {cells} |{ratios}')
    ours = result['ours']['wall']
    slowest = max((s for s in ORDER if s != 'total'), key=lambda s: ours[s])
    print(f'slowest stage (ours, wall): {slowest} ({ours[slowest]:.3f} s of {ours["total"]:.3f} s)')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--openpcdet', type=Path, default=os.environ.get('OPENPCDET_ROOT'))
    parser.add_argument('--cfg_file', type=Path, default=None, help="default: OpenPCDet's kitti_models/pv_rcnn.yaml")
    parser.add_argument('--threads', type=int, default=2)
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--points', type=int, default=20000)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--modes', nargs='+', default=['eval', 'train'], choices=['eval', 'train'])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = compare.load_cfg(args.cfg_file)
    saved = compare.snapshot()
    try:
        models: Dict[str, Optional[torch.nn.Module]]
        if args.openpcdet is not None:
            ours, theirs = compare.build_pair(cfg, compare.install_openpcdet(args.openpcdet.resolve()), args.seed)
            models = {'ours': ours, 'OpenPCDet': theirs}
        else:
            from pcdet_trail.models import build_network
            models = {'ours': build_network(cfg.MODEL, len(cfg.CLASS_NAMES), compare.dataset_stub(cfg))}
        print(f'PV-RCNN ({cfg.MODEL.PFE.NUM_KEYPOINTS} keypoints), 1 frame x {args.points} points, '
              f'{args.threads} threads, median of {args.repeats}; torch {torch.__version__}')
        for mode in args.modes:
            batch = compare.make_batch(cfg, 1, args.points, args.seed, mode='train' if mode == 'train' else 'test')
            print(f'{mode}: {batch["voxels"].shape[0]} voxels, {batch["points"].shape[0]} points')
            result = bench(models, batch, mode == 'train', args.repeats)
            print_table('eval forward (no grad) + post-processing' if mode == 'eval'
                        else 'train step: forward + loss + backward ("post" = loss + backward)', result)
    finally:
        compare.uninstall_openpcdet(saved)
    return 0


if __name__ == '__main__':
    sys.exit(main())
