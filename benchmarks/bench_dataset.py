"""Speed of the KITTI training pipeline and of the LiDAR simulator, on one core.

1. A training-mode KITTI frame (`KittiDataset.__getitem__` with the shipped kitti_dataset.yaml: load +
   FOV filter, gt_sampling (Car:20, Pedestrian:15, Cyclist:15, road plane), flip / rotation / scaling,
   range mask, shuffle, voxelisation); goal <= 60 ms. Per-stage times are taken inside the same calls.
2. The simulator writing a KITTI dataset (`--sim_frames`, default 100); goal < 60 s.

Frames come from the simulator (HDL-64E-like, ~120k points, ~19k in the camera FOV). The goals are the
references (no OpenPCDet can run here: it needs CUDA ops); the table prints our time / goal.

    python benchmarks/bench_dataset.py [--frames 40] [--repeats 5] [--sim_frames 100] [--data_path DIR]
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, set before numpy / torch load their thread pools

import argparse  # noqa: E402
import copy  # noqa: E402
import logging  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from easydict import EasyDict  # noqa: E402

from pcdet_trail.config import cfg_from_yaml_file  # noqa: E402
from pcdet_trail.datasets.dataset import ROOT_DIR  # noqa: E402
from pcdet_trail.datasets.kitti.kitti_dataset import KittiDataset, create_kitti_infos  # noqa: E402
from pcdet_trail.datasets.synthetic import kitti_writer  # noqa: E402

FRAME_GOAL_MS = 60.0
SIM_GOAL_S = 60.0
LOG = logging.getLogger("bench_dataset")


class StageTimer:
    """Wraps bound methods so every call adds its wall and CPU time to a stage."""

    def __init__(self):
        self.wall, self.cpu = defaultdict(float), defaultdict(float)

    def wrap(self, stage: str, func):
        def timed(*args, **kwargs):
            w0, c0 = time.perf_counter(), time.process_time()
            try:
                return func(*args, **kwargs)
            finally:
                self.wall[stage] += time.perf_counter() - w0
                self.cpu[stage] += time.process_time() - c0
        return timed

    def reset(self):
        self.wall.clear()
        self.cpu.clear()


def instrument(dataset: KittiDataset, timer: StageTimer) -> None:
    dataset.get_lidar = timer.wrap("load .bin", dataset.get_lidar)
    queue = dataset.data_augmentor.data_augmentor_queue
    queue[0] = timer.wrap("gt_sampling", queue[0])
    for k in range(1, len(queue)):
        queue[k] = timer.wrap("flip / rotation / scaling", queue[k])
    processors = dataset.data_processor.data_processor_queue
    names = ["range mask", "shuffle", "voxelisation"]
    for k in range(len(processors)):
        processors[k] = timer.wrap(names[k] if k < len(names) else "processor %d" % k, processors[k])


def prepare_data(frames: int, data_path: Path) -> Path:
    if (data_path / "kitti_dbinfos_train.pkl").exists():
        return data_path
    kitti_writer.write_dataset(data_path, frames, 1, seed=0, log=lambda *_: None)
    cfg = cfg_from_yaml_file(ROOT_DIR / "cfgs/dataset_configs/kitti_dataset.yaml", EasyDict())
    create_kitti_infos(cfg, ["Car", "Pedestrian", "Cyclist"], data_path, data_path, workers=1, logger=LOG)
    return data_path


def bench_frames(data_path: Path, repeats: int):
    cfg = cfg_from_yaml_file(ROOT_DIR / "cfgs/dataset_configs/kitti_dataset.yaml", EasyDict())
    dataset = KittiDataset(copy.deepcopy(cfg), ["Car", "Pedestrian", "Cyclist"], training=True, root_path=data_path,
                           logger=LOG)
    db_infos = dataset.data_augmentor.database_samplers()[0].db_infos
    timer = StageTimer()
    instrument(dataset, timer)
    np.random.seed(0)
    dataset[0]  # warm-up: numba kernels, file cache
    totals_wall, totals_cpu, stages = [], [], defaultdict(list)
    num_points, num_sampled = [], []
    for _ in range(repeats):
        for index in range(len(dataset)):
            timer.reset()
            w0, c0 = time.perf_counter(), time.process_time()
            sample = dataset[index]
            totals_wall.append((time.perf_counter() - w0) * 1e3)
            totals_cpu.append((time.process_time() - c0) * 1e3)
            for stage in timer.wall:
                stages[stage].append((timer.wall[stage] * 1e3, timer.cpu[stage] * 1e3))
            num_points.append(len(sample["points"]))
            num_sampled.append(len(sample["gt_boxes"]))
    return dataset, db_infos, totals_wall, totals_cpu, stages, num_points, num_sampled


def bench_simulator(frames: int):
    with tempfile.TemporaryDirectory() as tmp:
        w0, c0 = time.perf_counter(), time.process_time()
        kitti_writer.write_dataset(Path(tmp), frames, 0, seed=1, log=lambda *_: None)
        return time.perf_counter() - w0, time.process_time() - c0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=40, help="simulated training frames (half go to train)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--sim_frames", type=int, default=100)
    parser.add_argument("--data_path", default=None, help="reuse a KITTI root with infos (else a temp dir)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        data_path = prepare_data(args.frames, Path(args.data_path or tmp))
        dataset, db, wall, cpu, stages, num_points, num_boxes = bench_frames(data_path, args.repeats)
    print("\nKITTI training frame, 1 thread, %d samples (%d frames x %d); %.0f points and %.1f boxes per sample "
          "after sampling; database %s"
          % (len(wall), len(dataset), args.repeats, np.mean(num_points), np.mean(num_boxes),
             ", ".join("%s %d" % (k, len(v)) for k, v in db.items())))
    print("%-28s %12s %12s" % ("stage", "wall ms (med)", "CPU ms (med)"))
    for stage, values in stages.items():
        print("%-28s %12.2f %12.2f" % (stage, statistics.median(v[0] for v in values),
                                      statistics.median(v[1] for v in values)))
    med_wall, med_cpu = statistics.median(wall), statistics.median(cpu)
    print("%-28s %12.2f %12.2f" % ("total __getitem__", med_wall, med_cpu))
    print("\n%-32s %12s %12s %10s" % ("measure", "ours", "goal", "ours/goal"))
    print("%-32s %10.1f ms %10.1f ms %10.2f" % ("training frame (wall, median)", med_wall, FRAME_GOAL_MS,
                                                 med_wall / FRAME_GOAL_MS))
    print("%-32s %10.1f ms %10.1f ms %10.2f" % ("training frame (CPU, median)", med_cpu, FRAME_GOAL_MS,
                                                 med_cpu / FRAME_GOAL_MS))
    if args.sim_frames > 0:
        sim_wall, sim_cpu = bench_simulator(args.sim_frames)
        scale = 100.0 / args.sim_frames
        print("%-32s %10.1f s  %10.1f s  %10.2f" % ("simulator, 100 KITTI frames (wall)", sim_wall * scale, SIM_GOAL_S,
                                                    sim_wall * scale / SIM_GOAL_S))
        print("%-32s %10.1f s  %10.1f s  %10.2f" % ("simulator, 100 KITTI frames (CPU)", sim_cpu * scale, SIM_GOAL_S,
                                                    sim_cpu * scale / SIM_GOAL_S))


if __name__ == "__main__":
    main()
