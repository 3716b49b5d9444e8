"""The paper's label-efficiency protocol on the simulator (scripts/benchmark_label_efficiency.sh runs this).

Pre-train on a Waymo-format simulated set (no labels), fine-tune on a KITTI-format simulated set with 20 / 50 /
100 % of the labels (`DATA_CONFIG.LABEL_RATIO`), three ways — from scratch, ProposalContrast's pre-training
(`MODEL.TRAIL.DESCRIPTOR.ENABLED False` and `MODEL.TRAIL.ENCODER proposalcontrast`: backbone features only, its
vector-attention encoder) and TraIL-Det — over several seeds, and report
the mean +- std of the moderate mAP (3D AP at R40 over Car / Pedestrian / Cyclist, KITTI evaluator). At 20 %
it also runs the paper's Table 3 axes: k = 5 / 7 / 10 (`DESCRIPTOR.K`), multi-head attention off
(`MAE.NUM_HEADS 1`) and R-TraIL (`DESCRIPTOR.RING_RESTRICTED True`), for the detectors of `--ablation_detectors`
(default SECOND: the paper ablates one voxel detector, CenterPoint on WOD 20 %).

Detectors: SECOND (cfgs/kitti_models/second_tiny.yaml, pre-trained with cfgs/trail_models/second_tiny_kitti.yaml
on the Waymo-format set; the default, sized for a night on 2 cores) and, with `--detectors pointrcnn` (or
`second pointrcnn`), PointRCNN (cfgs/kitti_models/pointrcnn_tiny.yaml + cfgs/trail_models/pointrcnn_tiny_kitti.yaml:
4096 points, half widths; about half SECOND-tiny's cost per fine-tuning step on a CPU, a fifth per pre-training step);
`--detectors parta2`: Part-A2-Anchor (cfgs/kitti_models/PartA2_tiny.yaml) from SECOND's pre-training cfg (its UNetV2's
encoder is VoxelBackBone8x, key for key; the decoder starts at its initialisation), ~2x SECOND-tiny per step;
`--detectors centerpoint_2stage`: the two-stage CenterPoint (cfgs/kitti_models/pv_rcnn_centerhead_tiny.yaml, CenterHead +
PV-RCNN's second stage) from the same pre-training, ~5x per step.
The run list and a time estimate are printed first (`--dry_run` stops there).

Schedule: every fine-tune takes the same number of optimiser steps (`--finetune_iters`, default 800) whatever the
label ratio, so 20 % of the frames are seen 5x as often as 100 % (epochs = ceil(steps / steps per epoch)); the
comparison is then about labels, not about optimisation length. `--finetune_epochs N` instead gives every ratio
N epochs (OpenPCDet's usual protocol: fewer steps with fewer labels). `--jobs 2` runs two trainings at a time with
one thread each (~1.5x the throughput of one 2-thread run on 2 cores: the sparse kernels are serial).

Seeds: fine-tuning seed s seeds python / numpy / torch before `scripts/train.py` (initialisation, data order,
augmentation) and picks the labelled subset (`LABEL_RATIO_SEED s`); each pre-training variant is run once
(seed 0), so the spread covers fine-tuning only.

Pre-training set and views: `--pretrain_data waymo` (default; Waymo -> KITTI, aligned by `--align shift`:
DATA_CONFIG.SHIFT_COOR [0, 0, -1.73] puts Waymo's road where KITTI's is) or `kitti` (in-domain: unlabelled
KITTI-format frames of another simulator seed); `--views translate` (default: a shift per view only, no flip /
rotation / scaling) or `paper` (flips, [-pi, pi], [0.5, 1.5] per view). Each combination needs its own `--out`.

Fine-tuning LR of a pre-trained backbone: `--backbone_lr_scale F` fine-tunes the pre-trained variants with
`OPTIMIZATION.LR_SCALE` F on every module the pre-training checkpoint holds (SECOND: backbone_3d, backbone_2d), the
head at the cfg's LR, into their own folders (`finetune_<variant>_lrs<F>_r<R>_s<S>`); scratch runs are shared
with the unscaled plan (scratch has nothing pre-trained to protect), unless `--scale_scratch` scales the same modules
of scratch too (its own folders): the control of a frozen-backbone (F = 0, the modules frozen) or slow-backbone
fine-tuning, a random backbone under the same per-module LR. `--variants` runs a subset of the main variants (e.g.
`--variants scratch trail` for a control that does not need the ProposalContrast baseline).

Resumable: every run writes into its own folder and a finished run is recognised by its result file
(`ckpt/checkpoint_epoch_<E>.pth` for pre-training, `eval/.../result.txt` for fine-tuning) and skipped; a run
killed half-way resumes from its newest checkpoint (scripts/train.py's auto-resume). One invocation trains into a
results folder at a time: a second one is refused (`<out>/.lock`); `--report_only` only reads the runs.

    python benchmarks/label_efficiency.py --out output/label_efficiency            # the full run (a night)
    python benchmarks/label_efficiency.py --out /tmp/le --smoke                     # tiny sizes, minutes
    python benchmarks/label_efficiency.py --dry_run                                 # list the runs only
    python benchmarks/label_efficiency.py --out output/label_efficiency --report_only  # the finished runs so far
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

CLASSES = ("Car", "Pedestrian", "Cyclist")

# detector -> (fine-tuning cfg, TrailPretrain cfg of the same backbone, detector module that must exist)
DETECTORS = {
    "second": ("cfgs/kitti_models/second_tiny.yaml", "cfgs/trail_models/second_tiny_kitti.yaml",
               "pcdet_trail/models/detectors/second_net.py"),
    "pointrcnn": ("cfgs/kitti_models/pointrcnn_tiny.yaml", "cfgs/trail_models/pointrcnn_tiny_kitti.yaml",
                  "pcdet_trail/models/detectors/pointrcnn.py"),
    # Part-A2-Anchor: SECOND's pre-training (VoxelBackBone8x = UNetV2's encoder, same keys; the decoder is new)
    "parta2": ("cfgs/kitti_models/PartA2_tiny.yaml", "cfgs/trail_models/second_tiny_kitti.yaml",
               "pcdet_trail/models/detectors/PartA2_net.py"),
    # the two-stage CenterPoint on KITTI (CenterHead + PV-RCNN's second stage): SECOND's backbone chain
    "centerpoint_2stage": ("cfgs/kitti_models/pv_rcnn_centerhead_tiny.yaml", "cfgs/trail_models/second_tiny_kitti.yaml",
                           "pcdet_trail/models/detectors/pv_rcnn.py"),
}
# pre-training variant -> --set overrides of MODEL.TRAIL (None: fine-tune from scratch)
VARIANTS: Dict[str, Optional[List[str]]] = {
    "scratch": None,
    # ProposalContrast's own pre-training: the descriptor off and its encoder (one vector-attention layer with the
    # relative-position MLP, trail/pc_encoder.py); the earlier rows (docs/benchmarks_history.md) kept the TraIL MAE
    "proposalcontrast": ["MODEL.TRAIL.DESCRIPTOR.ENABLED", "False", "MODEL.TRAIL.ENCODER", "proposalcontrast"],
    "trail": [],
    "trail_k5": ["MODEL.TRAIL.DESCRIPTOR.K", "5"],
    "trail_k10": ["MODEL.TRAIL.DESCRIPTOR.K", "10"],
    "trail_single_head": ["MODEL.TRAIL.MAE.NUM_HEADS", "1"],
    "trail_r_trail": ["MODEL.TRAIL.DESCRIPTOR.RING_RESTRICTED", "True"],
    # the TraIL over up to 256 ball points of a pool holding (nearly) every point of the view (the default since
    # 2026-12-24, DESCRIPTOR.POINTS cloud, takes the 256 nearest of the view itself); `trail_slots` is the TraIL
    # of the rows before: over the 16 neighbour slots, a random 16-subset of the ball, different in each view
    "trail_ball256": ["MODEL.TRAIL.NEIGHBOUR_POOL", "16384", "MODEL.TRAIL.DESCRIPTOR.POINTS", "pool",
                      "MODEL.TRAIL.DESCRIPTOR.NSAMPLE", "256"],
    "trail_slots": ["MODEL.TRAIL.DESCRIPTOR.POINTS", "slots"],
    # the shipped tiny cfg of 2026-12-24 afternoon: ProposalContrast's per-view flips and any yaw (its campaign rows,
    # protocol v2, were measured under the name `trail` and moved here when the cfg changed to heading-keeping views)
    # the shipped cfg at a tenth of its pre-training LR (3e-4 peak): its backbone features keep ~75 of ~131
    # directions over the first 100 steps where 3e-3 collapses them to ~30, at the same IPD accuracy (2026-12-25)
    "trail_lr3e4": ["OPTIMIZATION.LR", "0.0003"],
    "trail_pc_views": ["DATA_CONFIG.TRAIL_VIEWS.VIEW_AUG.FLIP_X", "True", "DATA_CONFIG.TRAIL_VIEWS.VIEW_AUG.FLIP_Y",
                       "True", "DATA_CONFIG.TRAIL_VIEWS.VIEW_AUG.ROT_RANGE", "-3.14159265,3.14159265"],
}
# Rough seconds per training step (batch 2) on 2 idle cores, for the time estimate printed before a run:
# SECOND-tiny ~1 s (0.7 steps/s per job with --jobs 2); PointRCNN-tiny ~0.55 s (0.67-0.77 s per step per job at
# 1 thread with --jobs 2 at benchmark size, 2026-12-18; the smoke run's 1.4 s was a loaded machine).
# Part-A2-tiny ~2x SECOND-tiny, the KITTI two-stage CenterPoint ~5x (PV-RCNN-tiny's second stage; bench_detectors.py)
SEC_PER_ITER = {"second": 1.0, "pointrcnn": 0.55, "parta2": 2.0, "centerpoint_2stage": 5.0}
# pre-training steps (2 scenes = 4 views) at the fine-tuning voxels: SECOND-tiny 3.65 s at 1 thread with --jobs 2
# (2026-12-18; 0.2 m voxels took 1.8-2.9 s), i.e. ~2.4 s of 2 idle cores; PointRCNN-tiny 0.74-0.80 s per job
# at benchmark size (52-56 s per 70-step epoch), i.e. ~0.6 s
PRETRAIN_SEC_PER_ITER = {"second": 2.4, "pointrcnn": 0.6, "parta2": 2.4, "centerpoint_2stage": 2.4}
CORES = os.cpu_count() or 1
# throughput of 2 single-threaded jobs over one 2-thread job (the numba sparse kernels are serial)
PARALLEL_SPEEDUP = 1.5
# --views: per-view augmentation of the pre-training (they replace the cfg's DATA_CONFIG.TRAIL_VIEWS.VIEW_AUG
# augmentation keys; DROPOUT and MAX_POINTS stay the cfg's unless the setting names them). `translate` (the default, as the TrailPretrain cfgs
# ship since the 20 % benchmark chose it): a shift per view only, which leaves every object's heading and size
# as it was (the features are asked to agree across views, so whatever differs between the views is what they
# learn to ignore); `paper`: the paper's flips, [-pi, pi] rotation and [0.5, 1.5] scaling. Two strengths between
# them (the view-strength diagnostic of BENCHMARKS.md): `mild`, the shift plus U[-pi/8, pi/8] rotation and U[0.9, 1.1]
# scaling per view (no flips); `translate_drop`, the shift with half of the non-reserved points dropped per view
# (DROPOUT 0.5 instead of the cfg's 0.1: a density change, which keeps heading and size)
_SHIFT_ONLY = {"FLIP_X": False, "FLIP_Y": False, "ROT_RANGE": [0.0, 0.0], "SCALE_RANGE": [1.0, 1.0],
               "TRANSLATE_STD": [2.0, 2.0, 0.2]}
VIEWS = {"paper": {"FLIP_X": True, "FLIP_Y": True, "ROT_RANGE": [-3.14159265, 3.14159265], "SCALE_RANGE": [0.5, 1.5]},
         # ProposalContrast's released per-view flips / yaw / scale (the shipped second_tiny_kitti.yaml's on 2026-12-24
         # afternoon, campaign init `trail_pc_views`)
         "proposalcontrast": {"FLIP_X": True, "FLIP_Y": True, "ROT_RANGE": [-3.14159265, 3.14159265],
                              "SCALE_RANGE": [0.8, 1.25], "TRANSLATE_STD": [0.0, 0.0, 0.0]},
         "translate": dict(_SHIFT_ONLY),
         "mild": {**_SHIFT_ONLY, "ROT_RANGE": [-0.39269908, 0.39269908], "SCALE_RANGE": [0.9, 1.1]},
         "translate_drop": {**_SHIFT_ONLY, "DROPOUT": 0.5},
         # yaw within +-pi/4 and x[0.8, 1.25], no flips, no shift: the shipped second_tiny_kitti.yaml's since 2026-12-24
         "heading_kept": {"FLIP_X": False, "FLIP_Y": False, "ROT_RANGE": [-0.78539816, 0.78539816],
                          "SCALE_RANGE": [0.8, 1.25], "TRANSLATE_STD": [0.0, 0.0, 0.0]}}
VIEW_AUG_KEYS = ("FLIP_X", "FLIP_Y", "ROT_RANGE", "SCALE_RANGE", "TRANSLATE_STD")  # what --views replaces
KITTI_SENSOR_HEIGHT = 1.73  # KITTI's Velodyne above the road (m); Waymo's vehicle frame has the road at z = 0
UNLABELED_KITTI_SEED = 7  # --pretrain_data kitti: another simulator seed than the fine-tuning set (0)
MAIN_VARIANTS = ("scratch", "proposalcontrast", "trail")
ABLATION_VARIANTS = ("trail_k5", "trail", "trail_k10", "trail_single_head", "trail_r_trail")
EXTRA_VARIANTS = ("trail_ball256", "trail_slots")  # not in the paper's Table 3: run with --variants, reported beside the ablations
PAIRS = (("trail", "scratch"), ("proposalcontrast", "scratch"), ("trail", "proposalcontrast"))  # paired differences
LABELS = {"scratch": "Scratch", "proposalcontrast": "ProposalContrast (its encoder, TraIL off)",
          "trail": "TraIL-Det (k=7)",
          "trail_k5": "TraIL-Det k=5", "trail_k10": "TraIL-Det k=10", "trail_single_head": "TraIL-Det, 1 head",
          "trail_r_trail": "TraIL-Det, R-TraIL", "trail_ball256": "TraIL-Det, TraIL over 256 ball points",
          "trail_slots": "TraIL-Det, TraIL over the 16 slots"}


@dataclass
class Sizes:
    waymo_frames: int
    frames_per_sequence: int
    kitti_frames: int
    pretrain_epochs: int
    finetune_epochs: int  # used when finetune_iters is None
    batch: int
    # the same optimiser steps at every label ratio (epochs = ceil(iters / steps per epoch))
    finetune_iters: Optional[int] = None

    def finetune_epochs_for(self, ratio: float) -> int:
        """Fine-tuning epochs at `ratio`: `finetune_epochs`, or enough epochs for `finetune_iters` steps."""
        if self.finetune_iters is None:
            return self.finetune_epochs
        frames = min(self.kitti_frames // 2, max(1, round(ratio * (self.kitti_frames // 2))))
        steps_per_epoch = max(1, -(-frames // self.batch))
        return max(1, -(-self.finetune_iters // steps_per_epoch))


# A night on 2 idle cores for SECOND (`--jobs 2`, ~0.7 steps/s each): 800 fine-tuning steps at every label ratio
# (a probe, 2026-12-18: scratch at 100 % of the 40 training frames reached 55.5 moderate mAP after 800 steps; the
# previous 30 epochs = 120 steps at 20 % reached 0), x 39 runs (27 main + 12 Table-3 runs at 20 %) ~ 6.2 h, + 6
# pre-trainings of 10 epochs (700 steps) on the Waymo-format training sequences (~2 h, two at a time), + evaluation:
# ~8.5 h.
FULL = Sizes(waymo_frames=200, frames_per_sequence=20, kitti_frames=80, pretrain_epochs=10, finetune_epochs=30,
             batch=2, finetune_iters=800)
SMOKE = Sizes(waymo_frames=4, frames_per_sequence=2, kitti_frames=8, pretrain_epochs=1, finetune_epochs=1, batch=2)


def _cmd_text(cmd: Sequence) -> str:
    return " ".join(shlex.quote(str(c)) for c in cmd)


def _run(cmd: Sequence, log_file: Path, threads: Optional[int] = None, env_extra: Optional[Dict[str, str]] = None,
         tool: str = "label_efficiency") -> float:
    """Run `cmd` in the repo root, output appended to `log_file`; seconds taken; raise with its tail on failure.
    `threads`: OMP_NUM_THREADS for the child (parallel jobs split the cores), unless the caller set it;
    `env_extra`: more environment variables (shown before the command); `tool`: the error message's prefix."""
    log_file.parent.mkdir(parents=True, exist_ok=True)
    shown = "".join(f"{k}={v} " for k, v in (env_extra or {}).items()) + _cmd_text(cmd)
    print(f"$ {shown}   (log: {log_file})", flush=True)
    env = dict(os.environ, **(env_extra or {}))
    if threads is not None and not env.get("OMP_NUM_THREADS", "").strip():
        env["OMP_NUM_THREADS"] = str(threads)
    t0 = time.time()
    with open(log_file, "a") as log:
        log.write(f"\n$ {shown}\n")
        log.flush()
        proc = subprocess.run([str(c) for c in cmd], cwd=str(REPO), stdout=log, stderr=subprocess.STDOUT, env=env)
    if proc.returncode != 0:
        tail = log_file.read_text(errors="replace").splitlines()[-15:]
        raise SystemExit(f"{tool}: error: command failed (exit {proc.returncode}): {_cmd_text(cmd)}\n"
                         + "\n".join(tail))
    return time.time() - t0


def seeded_train(seed: int, train_args: List[str]) -> int:
    """`scripts/train.py --seed seed train_args` (python, numpy and torch seeded before the model is built)."""
    import runpy

    from pcdet_trail.engine import cli

    namespace = runpy.run_path(str(REPO / "scripts" / "train.py"), run_name="label_efficiency")
    return cli.run_guarded(lambda: namespace["main"](["--seed", str(seed), *train_args]), "train.py")


class Benchmark:
    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.sizes = dataclasses.replace(SMOKE if args.smoke else FULL)  # a copy: the options below change it
        if args.finetune_epochs:
            self.sizes.finetune_epochs = args.finetune_epochs
            self.sizes.finetune_iters = None
        if args.finetune_iters:
            self.sizes.finetune_iters = args.finetune_iters
        if args.kitti_frames:
            self.sizes.kitti_frames = args.kitti_frames
        if args.waymo_frames:
            self.sizes.waymo_frames = args.waymo_frames
        if args.pretrain_epochs:
            self.sizes.pretrain_epochs = args.pretrain_epochs
        self.out = Path(args.out).resolve()
        self.waymo = self.out / "data" / "sim_waymo"
        self.kitti_unlabeled = self.out / "data" / "sim_kitti_unlabeled"  # --pretrain_data kitti (in-domain)
        self.pretrain_root = self.waymo if args.pretrain_data == "waymo" else self.kitti_unlabeled
        self.kitti = self.out / "data" / "sim_kitti"
        self.py = sys.executable
        # parallel jobs split the cores between them (each child's OMP_NUM_THREADS); one job: train.py's default
        self.threads = max(1, CORES // args.jobs) if args.jobs > 1 else None

    # -- what runs
    def detectors(self) -> List[str]:
        found = [d for d in self.args.detectors if all((REPO / p).is_file() for p in DETECTORS[d])]
        for d in set(self.args.detectors) - set(found):
            print(f"[label_efficiency] {d}: skipped ({', '.join(p for p in DETECTORS[d] if not (REPO / p).is_file())}"
                  f" missing)", flush=True)
        return found

    def finetune_runs(self, detector: str) -> List[Tuple[str, float, int]]:
        """(variant, ratio, seed), seed-major: a run killed half-way has finished whole seeds first."""
        runs = []
        for s in self.args.seeds:
            for r in self.args.ratios:
                runs += [(v, r, s) for v in self.args.variants]
                if r == 0.2 and detector in self.args.ablation_detectors:
                    runs += [(v, r, s) for v in self.args.ablations if v != "trail"]
        return runs

    def pretrain_variants(self, detector: str) -> List[str]:
        return sorted({v for v, _, _ in self.finetune_runs(detector) if VARIANTS[v] is not None})

    def estimate_hours(self, detector: str) -> float:
        """Training iterations of the detector's runs x SEC_PER_ITER (evaluation and start-up not counted)."""
        s, n_train = self.sizes, self.sizes.kitti_frames // 2
        per_epoch = lambda frames: max(1, -(-frames // s.batch))  # noqa: E731  (ceil)
        iters = sum(per_epoch(min(n_train, max(1, round(r * n_train)))) * s.finetune_epochs_for(r)
                    for _, r, _ in self.finetune_runs(detector))
        pre_iters = len(self.pretrain_variants(detector)) * per_epoch(s.waymo_frames) * s.pretrain_epochs
        parallel = min(self.args.jobs, CORES) if self.args.jobs > 1 else 1
        speedup = 1.0 if parallel == 1 else PARALLEL_SPEEDUP * parallel / 2
        seconds = iters * SEC_PER_ITER[detector] + pre_iters * PRETRAIN_SEC_PER_ITER[detector]
        return seconds / speedup / 3600

    # -- data
    def simulate(self) -> None:
        s = self.sizes
        pretrain_set = ((self.waymo, "waymo", s.waymo_frames, 100, ["--frames_per_sequence", s.frames_per_sequence])
                        if self.args.pretrain_data == "waymo" else
                        (self.kitti_unlabeled, "kitti", s.waymo_frames, UNLABELED_KITTI_SEED, []))
        for root, fmt, frames, seed, extra in (pretrain_set, (self.kitti, "kitti", s.kitti_frames, 0, [])):
            stamp = f"{fmt} frames={frames} seed={seed} {extra}"
            if (root / ".stamp").is_file() and (root / ".stamp").read_text() == stamp:
                continue
            infos = [] if root == self.kitti_unlabeled else ["--create_infos"]  # UNLABELED KITTI reads no infos
            _run([self.py, "-m", "pcdet_trail.datasets.synthetic", "--out", root, "--format", fmt, "--frames", frames,
                  "--seed", seed, *infos, *extra], self.out / "logs" / f"simulate_{root.name}.log")
            _atomic_write(root / ".stamp", stamp)

    def pretrain_data_cfg(self, detector: str) -> Dict:
        """DATA_CONFIG of a TrailPretrain cfg of the detector's backbone reading the unlabelled set of
        `--pretrain_data`: the Waymo-format one (`waymo`, the default: OpenPCDet's waymo_dataset.yaml as its base and
        KITTI's 4 point features x, y, z, intensity, so the first conv of the backbone keeps its shape) or unlabelled
        KITTI-format frames (`kitti`, in-domain: kitti_dataset.yaml, another simulator seed than the fine-tuning
        set; the DATA_CONFIG base resets the pre-training cfg's FOV_POINTS_ONLY False to the dataset's True, so
        the views hold the camera's field of view as fine-tuning does, and second_tiny_kitti.yaml now says so). Waymo's road lies at z = 0, KITTI's 1.73 m below the sensor: `--align shift` (the default) moves the
        Waymo points by DATA_CONFIG.SHIFT_COOR [0, 0, -1.73] so that the backbone sees the road where fine-tuning
        shows it; `--align range` shifts the z range by +1.7 m instead (the input z then differs by 1.7 m between
        pre-training and fine-tuning; the earlier benchmark rows were made so). `--views` picks the per-view
        augmentation (`views_override`). `--pretrain_voxels finetune` (the default) takes the fine-tuning cfg's
        voxel size, points per voxel, voxel cap and sampled point count, so the backbone's filters learn at the
        scale they are fine-tuned at; `cfg` keeps the pre-training cfg's own (second_tiny_kitti.yaml: 0.2 m x/y
        voxels)."""
        from pcdet_trail.config import cfg_from_yaml_file
        from easydict import EasyDict

        base = cfg_from_yaml_file(DETECTORS[detector][1], EasyDict())
        pc_range = list(base.DATA_CONFIG.POINT_CLOUD_RANGE)
        views = _plain(base.DATA_CONFIG.TRAIL_VIEWS)
        kept = {k: v for k, v in views.get("VIEW_AUG", {}).items() if k not in VIEW_AUG_KEYS}
        views["VIEW_AUG"] = {**kept, **VIEWS[self.args.views]}
        data = {"UNLABELED": True, "DATA_AUGMENTOR": {"DISABLE_AUG_LIST": ["placeholder"], "AUG_CONFIG_LIST": []},
                "DATA_PROCESSOR": _plain(base.DATA_CONFIG.DATA_PROCESSOR), "TRAIL_VIEWS": views}
        if self.args.pretrain_data == "waymo":
            if self.args.align == "range":
                pc_range[2], pc_range[5] = pc_range[2] + 1.7, pc_range[5] + 1.7
            else:
                data["SHIFT_COOR"] = [0.0, 0.0, -KITTI_SENSOR_HEIGHT]
            data.update({"_BASE_CONFIG_": "cfgs/dataset_configs/waymo_dataset.yaml",
                         "SAMPLED_INTERVAL": {"train": 1, "test": 1},
                         "POINT_FEATURE_ENCODING": {"encoding_type": "absolute_coordinates_encoding",
                                                    "used_feature_list": ["x", "y", "z", "intensity"],
                                                    "src_feature_list": ["x", "y", "z", "intensity", "elongation"]}})
        else:
            data["_BASE_CONFIG_"] = "cfgs/dataset_configs/kitti_dataset.yaml"
        data["POINT_CLOUD_RANGE"] = pc_range
        if self.args.pretrain_voxels == "finetune":
            finetune = cfg_from_yaml_file(DETECTORS[detector][0], EasyDict())
            data["DATA_PROCESSOR"] = _processors_like(data["DATA_PROCESSOR"],
                                                      _plain(finetune.DATA_CONFIG.DATA_PROCESSOR))
        return data

    def pretrain_cfg_name(self, detector: str) -> str:
        return f"{detector}_trail_{self.args.pretrain_data}.yaml"

    def pretrain_cfg(self, detector: str) -> Path:
        """The pre-training cfg file (`pretrain_data_cfg`; with Waymo's class names on the Waymo set: labels are
        never read)."""
        import yaml

        path = self.out / "cfgs" / self.pretrain_cfg_name(detector)
        path.parent.mkdir(parents=True, exist_ok=True)
        body = {"_BASE_CONFIG_": str(REPO / DETECTORS[detector][1])}
        if self.args.pretrain_data == "waymo":
            body["CLASS_NAMES"] = ["Vehicle", "Pedestrian", "Cyclist"]
        body["DATA_CONFIG"] = self.pretrain_data_cfg(detector)
        # parallel pre-trainings of one detector write the same text: each rename is atomic, so no lock
        _atomic_write(path, yaml.safe_dump(body, sort_keys=False))
        return path

    def _check_pretrain_cfg(self, detector: str, out_dir: Path) -> None:
        """A finished pre-training is reused only if it was made with the DATA_CONFIG this invocation would use."""
        import yaml

        used = out_dir / self.pretrain_cfg_name(detector)  # train.py copies its cfg into the output folder
        if not used.is_file():
            return
        stored = (yaml.safe_load(used.read_text()) or {}).get("DATA_CONFIG")
        if stored != _plain(self.pretrain_data_cfg(detector)):
            raise SystemExit(f"label_efficiency: error: {out_dir} was pre-trained with another DATA_CONFIG than "
                             f"this invocation's (--pretrain_voxels {self.args.pretrain_voxels}, see {used}); "
                             f"use another --out or the options it was made with")

    # -- runs
    def _train_args(self, cfg_file, out_dir: Path, epochs: int, sets: Sequence, extra: Sequence = ()) -> List[str]:
        return [str(a) for a in ["--cfg_file", cfg_file, "--output_dir", out_dir, "--epochs", epochs,
                                 "--batch_size", self.sizes.batch, "--workers", self.args.workers,
                                 "--max_ckpt_save_num", 1, "--logger_iter_interval", 50, *extra, "--set", *sets]]

    def pretrain(self, detector: str, variant: str) -> Path:
        out_dir = self.out / "runs" / detector / f"pretrain_{variant}"
        ckpt = out_dir / "ckpt" / f"checkpoint_epoch_{self.sizes.pretrain_epochs}.pth"
        if ckpt.is_file():
            self._check_pretrain_cfg(detector, out_dir)
            return ckpt
        args = self._train_args(self.pretrain_cfg(detector), out_dir, self.sizes.pretrain_epochs,
                                ["DATA_CONFIG.DATA_PATH", self.pretrain_root, *VARIANTS[variant]])
        _run([self.py, __file__, "--seeded_train", "0", "--", *args], out_dir / "run.log", self.threads)
        return ckpt

    def lr_scaled(self, variant: str) -> bool:
        """Whether this variant's fine-tunes run with --backbone_lr_scale (pre-trained variants; scratch too with
        --scale_scratch)."""
        return self.args.backbone_lr_scale is not None and (VARIANTS[variant] is not None or self.args.scale_scratch)

    def finetune_dir(self, detector: str, variant: str, ratio: float, seed: int) -> Path:
        scaled = f"_lrs{self.args.backbone_lr_scale:g}" if self.lr_scaled(variant) else ""
        return self.out / "runs" / detector / f"finetune_{variant}{scaled}_r{int(round(ratio * 100))}_s{seed}"

    def finetune_result(self, detector: str, variant: str, ratio: float, seed: int) -> Path:
        """The evaluation file a finished fine-tuning run leaves (its last epoch on the val half)."""
        epochs = self.sizes.finetune_epochs_for(ratio)
        return (self.finetune_dir(detector, variant, ratio, seed) / "eval" / "eval_with_train" / f"epoch_{epochs}"
                / "val" / "result.txt")

    def finetune(self, detector: str, variant: str, ratio: float, seed: int) -> Path:
        out_dir = self.finetune_dir(detector, variant, ratio, seed)
        epochs = self.sizes.finetune_epochs_for(ratio)
        result = self.finetune_result(detector, variant, ratio, seed)
        if result.is_file():
            return result
        sets = ["DATA_CONFIG.DATA_PATH", self.kitti, "DATA_CONFIG.LABEL_RATIO", ratio,
                "DATA_CONFIG.LABEL_RATIO_SEED", seed]
        extra = []
        if VARIANTS[variant] is not None:
            extra = ["--pretrained_model", self.pretrain(detector, variant)]
        if self.lr_scaled(variant):  # scratch: the modules a TraIL-Det checkpoint of this detector holds
            ckpt = self.pretrain(detector, variant if VARIANTS[variant] is not None else "trail")
            sets += ["OPTIMIZATION.LR_SCALE", ",".join(f"{m}:{self.args.backbone_lr_scale:g}"
                                                       for m in pretrained_modules(ckpt))]
        args = self._train_args(DETECTORS[detector][0], out_dir, epochs, sets, extra)
        _run([self.py, __file__, "--seeded_train", seed, "--", *args], out_dir / "run.log", self.threads)
        return result

    # -- the whole thing
    def run(self) -> Dict:
        t0 = time.time()
        dets = self.detectors()
        plan = {d: self.finetune_runs(d) for d in dets}
        total = sum(len(r) for r in plan.values())
        print(f"[label_efficiency] {total} fine-tuning runs, {sum(len(self.pretrain_variants(d)) for d in dets)} "
              f"pre-training runs, sizes {self.sizes}; estimated "
              + ", ".join(f"{d} ~{self.estimate_hours(d):.1f} h" for d in dets)
              + " of training on 2 idle cores (a rough guess; evaluation not counted)", flush=True)
        if self.args.dry_run:
            for d, runs in plan.items():
                for v, r, s in runs:
                    print(f"  {d} {v} ratio={r} seed={s}")
            return {}
        if self.args.report_only:
            return self.report_finished(plan)
        self.out.mkdir(parents=True, exist_ok=True)
        with _exclusive(self.out):
            return self._train(t0, plan, total)

    def _train(self, t0: float, plan: Dict[str, List[Tuple[str, float, int]]], total: int) -> Dict:
        """Simulate, pre-train, fine-tune (finished runs skipped), report; the wall time saved after every run."""
        dets = list(plan)
        self.simulate()
        self._save_wall(t0)
        results: Dict = {}
        jobs = [(d, v, r, s) for d, runs in plan.items() for v, r, s in runs]
        pretrains = [(d, v) for d in dets for v in self.pretrain_variants(d)]
        counter = iter(range(1, total + 1))
        lock = threading.Lock()

        def finetune(job: Tuple[str, str, float, int]) -> None:
            d, v, r, s = job
            with lock:
                print(f"[label_efficiency {next(counter)}/{total} | {(time.time() - t0) / 60:.1f} min] {d} {v} "
                      f"{r:.0%} seed {s}", flush=True)
            m_ap = _moderate_map(self.finetune(d, v, r, s))
            with lock:
                results.setdefault(d, {}).setdefault(v, {}).setdefault(r, {})[s] = m_ap
                self._save_wall(t0)

        def pretrain(job: Tuple[str, str]) -> None:
            self.pretrain(*job)
            with lock:
                self._save_wall(t0)

        self._parallel(pretrain, pretrains)  # every fine-tune's checkpoint first
        self._parallel(finetune, jobs)
        results = _sorted_results(results)
        _atomic_write(self.out / "results.json", json.dumps(_jsonable(results), indent=2))
        self.report(results, self._save_wall(t0), time.time() - t0)
        return results

    def report_finished(self, plan: Dict[str, List[Tuple[str, float, int]]]) -> Dict:
        """Tabulate the plan's finished runs (a cell without one reads n/a) and train nothing: a look at a long
        run's results so far, or at runs made by several invocations into one results folder."""
        results: Dict = {}
        missing = []
        for d, runs in plan.items():
            for v, r, s in runs:
                result = self.finetune_result(d, v, r, s)
                if result.is_file():
                    results.setdefault(d, {}).setdefault(v, {}).setdefault(r, {})[s] = _moderate_map(result)
                else:
                    missing.append(f"{d} {v} {r:.0%} seed {s}")
        total = sum(len(runs) for runs in plan.values())
        print(f"[label_efficiency] report only: {total - len(missing)} of {total} runs finished"
              + (f"; not finished: {', '.join(missing)}" if missing else ""), flush=True)
        results = _sorted_results(results)
        self.report(results, self._spent_wall(), 0.0, missing=len(missing), total=total)
        return results

    def _parallel(self, fn, items: Sequence) -> None:
        """fn(item) for every item, `--jobs` at a time (in order when 1); the first failure stops the rest."""
        if self.args.jobs <= 1:
            for item in items:
                fn(item)
            return
        with ThreadPoolExecutor(max_workers=self.args.jobs) as pool:
            futures = [pool.submit(fn, item) for item in items]
            try:
                for f in futures:
                    f.result()
            except BaseException:
                for f in futures:
                    f.cancel()
                raise

    def _save_wall(self, t0: float) -> float:
        """Wall seconds over every invocation (a resumed run adds to the killed ones); returns the total."""
        if not hasattr(self, "_wall_base"):
            self._wall_base = self._spent_wall()
        total = self._wall_base + (time.time() - t0)
        _atomic_write(self.out / "wall_time_s.json", json.dumps({"done": total}))
        return total

    def _spent_wall(self) -> float:
        """Wall seconds the earlier invocations into this results folder recorded (0 for a new folder)."""
        state = self.out / "wall_time_s.json"
        return float(json.loads(state.read_text())["done"]) if state.is_file() else 0.0

    def report(self, results: Dict, wall: float, this_wall: float, missing: int = 0, total: int = 0) -> None:
        md = [f"## Label efficiency on the simulator ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
              f"{', smoke sizes' if self.args.smoke else ''})", "",
              f"Command: `{_cmd_text(self.args.command)}`  ",
              f"Machine: {_machine()}  ",
              f"Wall time: {wall / 60:.1f} min over all invocations into this results folder (this invocation: "
              f"{this_wall / 60:.1f} min)  ",
              f"Sizes: {self._pretrain_set_text()} for pre-training "
              f"({self.sizes.pretrain_epochs} epochs), {self.sizes.kitti_frames} KITTI-format frames (half train, "
              f"half val) for fine-tuning ({self._schedule_text()}), batch {self.sizes.batch}; seeds "
              f"{list(self.args.seeds)}. Metric: moderate mAP, 3D AP R40 over {', '.join(CLASSES)} on the val half, "
              f"mean ± std over seeds.", ""]
        if self.args.backbone_lr_scale is not None:
            whose = "every variant's backbone, scratch's too," if self.args.scale_scratch else \
                "the pre-trained variants' backbones"
            frozen = " (0: frozen)" if self.args.backbone_lr_scale == 0 else ""
            md += [f"Fine-tuning: {whose} at {self.args.backbone_lr_scale:g} x the LR{frozen} (`--backbone_lr_scale`, "
                   f"`OPTIMIZATION.LR_SCALE`), the head at the cfg's"
                   + ("." if self.args.scale_scratch else "; scratch unscaled."), ""]
        if self.args.report_only:
            md += [f"Report only (`--report_only`): {total - missing} of the {total} runs of this plan finished; "
                       "a cell's n counts its finished seeds.", ""]
        for det, by_variant in results.items():
            md += [f"### {det}", "", "| pre-training | " + " | ".join(f"{r:.0%} labels" for r in self.args.ratios)
                   + " |", "|---|" + "---|" * len(self.args.ratios)]
            for v in MAIN_VARIANTS:
                md.append(f"| {LABELS[v]} | " + " | ".join(_mean_std(by_variant.get(v, {}).get(r)) for r in
                                                           self.args.ratios) + " |")
            md += ["", "Differences paired by seed (one seed = one labelled subset and one initialisation for all "
                   "variants): mean ± std of the per-seed differences, and in how many seeds the first is above.", "",
                   "| difference | " + " | ".join(f"{r:.0%} labels" for r in self.args.ratios) + " |",
                   "|---|" + "---|" * len(self.args.ratios)]
            for a, b in PAIRS:
                md.append(f"| {LABELS[a]} − {LABELS[b]} | " + " | ".join(
                    _paired(by_variant.get(a, {}).get(r), by_variant.get(b, {}).get(r)) for r in self.args.ratios)
                    + " |")
            ablations = _table3_variants(by_variant)
            plots = [self.plot(det, by_variant)]
            if any(v not in MAIN_VARIANTS for v in ablations):
                md += ["", f"Table-3 axes at 20 % labels ({det}), differences paired by seed:", "",
                       "| variant | moderate mAP | Δ vs scratch | Δ vs TraIL-Det (k=7) |", "|---|---|---|---|"]
                scratch, trail = (by_variant.get(v, {}).get(0.2) for v in ("scratch", "trail"))
                for v in ablations:
                    m_aps = by_variant[v][0.2]
                    vs_scratch, vs_trail = ("—" if v == ref else _paired(m_aps, base)
                                            for ref, base in (("scratch", scratch), ("trail", trail)))
                    md.append(f"| {LABELS[v]} | {_mean_std(m_aps)} | {vs_scratch} | {vs_trail} |")
                plots.append(self.plot_table3(det, by_variant, ablations))
            md += [""] + [f"Plot: `{plot}`" + ("  " if i + 1 < len(plots) else "") for i, plot in enumerate(plots)]
            md += [""]
        text = "\n".join(md) + "\n"
        _atomic_write(self.out / "results.md", text)
        print("\n" + text, flush=True)
        bench_md = Path(self.args.benchmarks_md)
        bench_md.parent.mkdir(parents=True, exist_ok=True)
        before = bench_md.read_text() if bench_md.is_file() else ""
        before = before or "# Benchmarks (appended by the long benchmark scripts)\n\n"
        _atomic_write(bench_md, before + text + "\n")  # a kill mid-write leaves the old file, not half a report
        print(f"[label_efficiency] appended to {bench_md}", flush=True)

    def _pretrain_set_text(self) -> str:
        """The unlabelled set and the views, as the report states them."""
        views = f"{self.args.views} views (`--views {self.args.views}`)"
        if self.args.pretrain_data == "waymo":
            return f"{self.sizes.waymo_frames} Waymo-format frames (`--align {self.args.align}`), {views},"
        return (f"{self.sizes.waymo_frames} unlabelled KITTI-format frames of simulator seed {UNLABELED_KITTI_SEED} "
                f"(in-domain, `--pretrain_data kitti`), {views},")

    def _schedule_text(self) -> str:
        if self.sizes.finetune_iters is None:
            return f"{self.sizes.finetune_epochs} epochs at every label ratio"
        epochs = ", ".join(f"{r:.0%}: {self.sizes.finetune_epochs_for(r)}" for r in self.args.ratios)
        return f"{self.sizes.finetune_iters} optimiser steps at every label ratio, i.e. epochs {epochs}"

    def plot(self, det: str, by_variant: Dict) -> Path:
        path = self.out / f"label_efficiency_{det}{self._plot_suffix()}.png"
        with _saved_axes(path, figsize=(6, 4)) as ax:
            ratios = list(self.args.ratios)
            for v in MAIN_VARIANTS:
                means = [_mean(by_variant.get(v, {}).get(r)) for r in ratios]
                stds = [_std(by_variant.get(v, {}).get(r)) for r in ratios]
                xs = [100 * r for r, m in zip(ratios, means) if m is not None]
                if xs:
                    ax.errorbar(xs, [m for m in means if m is not None],
                                yerr=[s for s, m in zip(stds, means) if m is not None], marker="o", capsize=3,
                                label=LABELS[v])
            ax.set_xlabel("labelled fraction of the training frames (%)")
            ax.set_ylabel("moderate mAP, 3D R40 (%)")
            ax.set_title(f"{det}: label efficiency on simulated KITTI")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        return path

    def plot_table3(self, det: str, by_variant: Dict, variants: List[str]) -> Path:
        """AP bars of the Table-3 variants at 20 % labels: mean ± std over seeds, one line per seed."""
        path = self.out / f"label_efficiency_{det}_table3{self._plot_suffix()}.png"
        with _saved_axes(path, figsize=(max(7.0, 1.2 * len(variants)), 4.2)) as ax:
            for x, v in enumerate(variants):
                ax.bar(x, _mean(by_variant[v][0.2]), yerr=_std(by_variant[v][0.2]), capsize=3, alpha=0.6,
                       color="0.6" if v in ("scratch", "proposalcontrast") else "tab:blue")
            seeds = sorted({s for v in variants for s in by_variant[v][0.2]})
            for seed in seeds:  # one line per seed: the differences are paired by seed
                xs = [x for x, v in enumerate(variants) if by_variant[v][0.2].get(seed) is not None]
                ax.plot(xs, [by_variant[variants[x]][0.2][seed] for x in xs], ".-", lw=0.8, markersize=6,
                        label=f"seed {seed}")
            ax.legend(fontsize=7)
            ax.set_xticks(range(len(variants)))
            ax.set_xticklabels([textwrap.fill(LABELS[v], 11, break_long_words=False) for v in variants], fontsize=7)
            ax.set_ylabel("moderate mAP, 3D R40 (%)")
            ax.set_title(f"{det}: Table-3 axes at 20 % labels (bars: mean ± std, lines: seeds)")
            ax.grid(alpha=0.3, axis="y")
        return path

    def _plot_suffix(self) -> str:
        if self.args.backbone_lr_scale is None:
            return ""
        return f"_lrs{self.args.backbone_lr_scale:g}" + ("_all" if self.args.scale_scratch else "")


@contextlib.contextmanager
def _saved_axes(path: Path, figsize: Tuple[float, float]):
    """One matplotlib axes (headless backend), saved to `path` when the block ends without error, always closed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=figsize, dpi=110)
    try:
        yield ax
        fig.savefig(path, bbox_inches="tight")
    finally:
        plt.close(fig)


def _table3_variants(by_variant: Dict) -> List[str]:
    """The variants with 20 % results in Table-3 order: scratch, TraIL off, then the TraIL-Det axes."""
    order = ("scratch", "proposalcontrast") + ABLATION_VARIANTS + EXTRA_VARIANTS
    return [v for v in order if by_variant.get(v, {}).get(0.2)]


def pretrained_modules(ckpt: Path) -> List[str]:
    """Top-level modules whose weights a pre-training checkpoint holds (its TraIL-Det heads left out)."""
    import torch

    state = torch.load(str(ckpt), map_location="cpu", weights_only=True)["model_state"]
    names = dict.fromkeys(key.split(".")[0] for key in state if "." in key)
    return [n for n in names if not n.startswith("trail_")]


def _processors_like(processors: List[Dict], reference: List[Dict]) -> List[Dict]:
    """`processors` with the voxel / point-sampling sizes of the same-named processors in `reference`."""
    sizes = {"transform_points_to_voxels": ("VOXEL_SIZE", "MAX_POINTS_PER_VOXEL", "MAX_NUMBER_OF_VOXELS"),
             "sample_points": ("NUM_POINTS",)}
    by_name = {p["NAME"]: p for p in reference}
    out = []
    for proc in processors:
        proc = dict(proc)
        for key in sizes.get(proc["NAME"], ()):
            if proc["NAME"] in by_name and key in by_name[proc["NAME"]]:
                proc[key] = by_name[proc["NAME"]][key]
        out.append(proc)
    return out


def _atomic_write(path: Path, text: str) -> None:
    """Write `text` to a unique temporary file next to `path`, then rename it over `path` (safe with concurrent
    writers: each has its own temporary file)."""
    fd, tmp = tempfile.mkstemp(dir=str(path.parent), prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _plain(value):
    """EasyDict / list tree -> plain dicts and lists (for yaml.safe_dump)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _moderate_map(result_file: Path) -> Optional[float]:
    from pcdet_trail.engine.eval_utils import moderate_map

    return moderate_map(result_file.read_text(), metric="3d", recall="R40", class_names=list(CLASSES))


def _values(by_seed: Optional[Dict]) -> List[float]:
    return [v for v in (by_seed or {}).values() if v is not None]


def _mean(by_seed: Optional[Dict]) -> Optional[float]:
    vals = _values(by_seed)
    return float(np.mean(vals)) if vals else None


def _std(by_seed: Optional[Dict]) -> float:
    vals = _values(by_seed)
    return float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0


def _mean_std(by_seed: Optional[Dict]) -> str:
    m = _mean(by_seed)
    if m is None:
        return "n/a"
    n = len(_values(by_seed))
    return f"{m:.2f} (n=1)" if n == 1 else f"{m:.2f} ± {_std(by_seed):.2f} (n={n})"  # no spread from one seed


@contextlib.contextmanager
def _exclusive(folder: Path):
    """Hold an exclusive lock on `folder`/.lock while training into it: a second invocation into the same results
    folder would race on the runs' checkpoints and overwrite the wall-time count, so it is refused with a clear
    error (no lock where `fcntl` is missing, i.e. on Windows)."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    lock_file = folder / ".lock"
    with open(lock_file, "a+") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.seek(0)
            holder = handle.read().strip() or "?"
            raise SystemExit(f"label_efficiency: error: {folder} is in use by another invocation (pid {holder}, "
                             f"lock {lock_file}); wait for it to finish or choose another --out") from None
        handle.seek(0)
        handle.truncate()
        handle.write(str(os.getpid()))
        handle.flush()
        try:
            yield
        finally:
            handle.truncate(0)
            fcntl.flock(handle, fcntl.LOCK_UN)


def _paired(first: Optional[Dict], second: Optional[Dict]) -> str:
    """first − second over the seeds both have: mean ± std (n, how many seeds first is above); n/a if none."""
    seeds = [s for s in (first or {}) if first[s] is not None and (second or {}).get(s) is not None]
    if not seeds:
        return "n/a"
    diffs = [first[s] - second[s] for s in seeds]
    above = sum(d > 0 for d in diffs)
    spread = f" ± {float(np.std(diffs, ddof=1)):.2f}" if len(diffs) > 1 else ""
    return f"{float(np.mean(diffs)):+.2f}{spread} (n={len(diffs)}, above in {above}/{len(diffs)})"


def _sorted_results(results: Dict) -> Dict:
    """{detector: {variant: {ratio: {seed: mAP}}}} with ratios and seeds in ascending order."""
    return {d: {v: {r: dict(sorted(by_s.items())) for r, by_s in sorted(by_r.items())} for v, by_r in by_v.items()}
            for d, by_v in results.items()}


def _jsonable(results: Dict) -> Dict:
    return {d: {v: {f"{r:g}": {str(s): m for s, m in by_seed.items()} for r, by_seed in by_r.items()}
                for v, by_r in by_v.items()} for d, by_v in results.items()}


def _machine() -> str:
    import torch

    cpu = platform.processor() or "cpu"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    load = ", load average %.1f / %.1f / %.1f" % os.getloadavg() if hasattr(os, "getloadavg") else ""
    return (f"{platform.node()}, {cpu}, {os.cpu_count()} cores, {gpu}, torch {torch.__version__} "
            f"({torch.get_num_threads()} threads), Python {platform.python_version()}{load}")


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="label-efficiency benchmark on simulated data (resumable)")
    p.add_argument("--out", default="output/label_efficiency", help="results folder (data, runs, tables, plots)")
    p.add_argument("--smoke", action="store_true", help="tiny sizes: checks the pipeline in minutes")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="default 0 1 2 (--smoke: 0 1)")
    p.add_argument("--ratios", type=float, nargs="+", default=None, help="default 0.2 0.5 1.0 (--smoke: 0.2 1.0)")
    p.add_argument("--detectors", nargs="+", default=None, choices=sorted(DETECTORS),
                   help="default second (a night); pointrcnn (the tiny cfg): ~2.5 h; parta2 (Part-A2-Anchor tiny, "
                        "SECOND's pre-training): ~2x second; centerpoint_2stage (CenterHead + PV-RCNN stage 2, "
                        "SECOND's pre-training): ~5x second")
    p.add_argument("--ablations", nargs="*", default=list(ABLATION_VARIANTS), choices=list(ABLATION_VARIANTS),
                   help="Table-3 variants run at 20 %% (default all; none: --ablations)")
    p.add_argument("--ablation_detectors", nargs="*", default=["second"], choices=sorted(DETECTORS),
                   help="detectors the Table-3 variants run for (default second: the paper ablates one voxel "
                        "detector, CenterPoint on WOD 20 %%; --ablation_detectors second pointrcnn for both)")
    p.add_argument("--pretrain_epochs", type=int, default=None)
    p.add_argument("--finetune_epochs", type=int, default=None)
    p.add_argument("--finetune_iters", type=int, default=None,
                   help="optimiser steps per fine-tuning run at every label ratio (epochs follow); the default sizes "
                        "use this")
    p.add_argument("--kitti_frames", type=int, default=None,
                   help="KITTI-format frames simulated (half train, half val)")
    p.add_argument("--waymo_frames", type=int, default=None, help="Waymo-format frames simulated for pre-training")
    p.add_argument("--jobs", type=int, default=min(2, CORES),
                   help="runs at a time, the cores split between them (default 2, 1 on a 1-core machine: on 2 cores "
                        "two 1-thread runs are ~1.5x faster than one 2-thread run)")
    p.add_argument("--pretrain_data", choices=("waymo", "kitti"), default="waymo",
                   help="unlabelled pre-training set: Waymo-format (cross-domain, default) or KITTI-format frames of "
                        "another simulator seed (in-domain); --waymo_frames sets its size either way")
    p.add_argument("--align", choices=("shift", "range"), default="shift",
                   help="Waymo -> KITTI: SHIFT_COOR [0, 0, -1.73] on the Waymo points (default) or the z range "
                        "shifted by +1.7 m (the earlier rows)")
    p.add_argument("--views", choices=sorted(VIEWS), default="translate",
                   help="per-view augmentation of the pre-training: a shift per view only (default, as the "
                        "TrailPretrain cfgs ship), the paper's (flips, rotation, scaling), or between them: mild "
                        "(shift, +-pi/8 rotation, [0.9, 1.1] scaling), translate_drop (shift, 50 %% point dropout)")
    p.add_argument("--pretrain_voxels", choices=("finetune", "cfg"), default="finetune",
                   help="pre-training voxel size / voxel cap / sampled points: the fine-tuning cfg's (default) or the "
                        "pre-training cfg's own (second_tiny_kitti.yaml: 0.2 m x/y voxels)")
    p.add_argument("--backbone_lr_scale", type=float, default=None,
                   help="fine-tune the pre-trained variants with OPTIMIZATION.LR_SCALE F on the pre-trained modules "
                        "(their own run folders; scratch unscaled unless --scale_scratch); 0 freezes them")
    p.add_argument("--scale_scratch", action="store_true",
                   help="with --backbone_lr_scale: scratch's backbone modules at the same scale (the control)")
    p.add_argument("--variants", nargs="+", default=list(MAIN_VARIANTS), choices=list(VARIANTS),
                   help="variants to run at every ratio (default the three main ones; a Table-3 variant here runs "
                        "without the other ablations, e.g. --variants trail_ball256 --ablations)")
    p.add_argument("--workers", type=int, default=0)
    p.add_argument("--benchmarks_md", default=None,
                   help="markdown file appended to (default BENCHMARKS.md; --smoke: <out>/BENCHMARKS.md)")
    p.add_argument("--dry_run", action="store_true", help="list the runs and stop")
    p.add_argument("--report_only", action="store_true",
                   help="tabulate the finished runs of this plan (n/a where none) and append the report; trains "
                        "nothing")
    args = p.parse_args(argv)
    args.command = ["python", "benchmarks/label_efficiency.py", *(argv if argv is not None else sys.argv[1:])]
    args.seeds = args.seeds if args.seeds is not None else ([0, 1] if args.smoke else [0, 1, 2])
    args.ratios = args.ratios if args.ratios is not None else ([0.2, 1.0] if args.smoke else [0.2, 0.5, 1.0])
    args.detectors = args.detectors or ["second"]
    if args.benchmarks_md is None:
        args.benchmarks_md = str(Path(args.out) / "BENCHMARKS.md") if args.smoke else str(REPO / "BENCHMARKS.md")
    for r in args.ratios:
        if not 0.0 < r <= 1.0:
            p.error(f"--ratios: {r} is not in (0, 1]")
    if args.backbone_lr_scale is not None and not args.backbone_lr_scale >= 0:
        p.error(f"--backbone_lr_scale: expected a number >= 0, got {args.backbone_lr_scale}")
    if args.scale_scratch and args.backbone_lr_scale is None:
        p.error("--scale_scratch: needs --backbone_lr_scale F (the scale scratch's backbone gets)")
    for key in ("jobs", "finetune_iters", "finetune_epochs", "pretrain_epochs", "kitti_frames", "waymo_frames"):
        value = getattr(args, key)
        if value is not None and value < 1:
            p.error(f"--{key}: expected a positive integer, got {value}")
    return args


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--seeded_train"]:  # internal: python label_efficiency.py --seeded_train SEED -- <train.py args>
        if len(argv) < 3 or argv[2] != "--":
            raise SystemExit("label_efficiency: error: --seeded_train SEED -- <scripts/train.py arguments>")
        return seeded_train(int(argv[1]), argv[3:])
    Benchmark(parse_args(argv)).run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
