#!/usr/bin/env bash
# The paper's label-efficiency experiment on the simulator (outside CI; sized for a night on 2 CPU cores):
# pre-train on a Waymo-format simulated set without labels, fine-tune on a KITTI-format simulated set with
# 20 / 50 / 100 % of the labels — scratch vs ProposalContrast-style (TraIL off) vs TraIL-Det, 3 seeds, mean ± std
# of the moderate mAP — for SECOND (`--detectors pointrcnn` runs PointRCNN-tiny instead, ~2.5 h; the
# run list and a time estimate are printed first), plus the paper's Table 3 axes (k = 5 / 7 / 10, multi-head
# on / off, R-TraIL on / off) at 20 % for the detectors of `--ablation_detectors` (default second: the paper
# ablates one voxel detector; `--ablation_detectors second pointrcnn` adds PointRCNN's: its plan ~3.8 h then).
# Every fine-tune takes 800 optimiser steps whatever its label ratio (`--finetune_iters`; `--finetune_epochs N` for N epochs at every ratio instead). Writes results.md, results.json,
# label_efficiency_<detector>.png and (once a Table-3 variant has run) label_efficiency_<detector>_table3.png,
# AP bars at 20 % with a line per seed, to the results folder and appends the tables, the exact command, the
# machine and the wall time to BENCHMARKS.md. The driver is benchmarks/label_efficiency.py.
#
# Resumable: run the same command again after a kill; finished runs (their result files) are skipped and a
# run killed half-way resumes from its newest checkpoint. One invocation per results folder at a time (a second
# is refused: <out>/.lock).
#
#   bash scripts/benchmark_label_efficiency.sh                       # the full run -> output/label_efficiency (~8.5 h)
#   bash scripts/benchmark_label_efficiency.sh --smoke --out /tmp/le # tiny sizes: checks the pipeline in minutes
#   bash scripts/benchmark_label_efficiency.sh --dry_run             # list the runs
#   bash scripts/benchmark_label_efficiency.sh --report_only         # tabulate the runs finished so far, train nothing
# Other options: --seeds 0 1 2, --ratios 0.2 0.5 1.0, --detectors second pointrcnn, --ablations [NAME ...]
# --ablation_detectors [DET ...] (trail_k5 trail trail_k10 trail_single_head trail_r_trail; none with a bare --ablations), --pretrain_epochs N,
# --finetune_iters N, --finetune_epochs N, --jobs N, --kitti_frames N, --waymo_frames N, --workers N, --benchmarks_md FILE (--smoke writes <out>/BENCHMARKS.md instead),
# --backbone_lr_scale F (pre-trained backbones fine-tuned at F x the LR: OPTIMIZATION.LR_SCALE), --report_only, --dry_run.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
exec "${PYTHON:-python3}" benchmarks/label_efficiency.py "$@"
