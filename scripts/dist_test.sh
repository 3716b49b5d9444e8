#!/usr/bin/env bash
# Distributed evaluation on torchrun, as OpenPCDet's scripts/dist_test.sh / torch_test.sh.
#
#   bash scripts/dist_test.sh NGPUS [test.py arguments...]
#   bash scripts/dist_test.sh 2 --cfg_file cfgs/kitti_models/second.yaml --ckpt ckpt/checkpoint_epoch_80.pth
#   bash scripts/dist_test.sh 2 --cfg_file cfgs/kitti_models/second.yaml --eval_all
#
# Each process evaluates its share of the test set; rank 0 gathers the results in dataset order and runs
# the evaluator, so the numbers equal a single-process run. NCCL on CUDA, Gloo (CPU processes) otherwise.
# Multi-node and port settings: as in dist_train.sh (NNODES, NODE_RANK, MASTER_ADDR, MASTER_PORT, TORCHRUN_ARGS).
set -euo pipefail
SCRIPT_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
PYTHON="${PYTHON:-python}"
if [[ $# -lt 1 || "$1" == "-h" || "$1" == "--help" ]]; then
  sed -n '2,/^set -euo/p' "${BASH_SOURCE[0]}" | sed '$d' | sed 's/^# \{0,1\}//'
  [[ $# -ge 1 ]] && exit 0 || exit 2
fi
exec "${PYTHON}" -m pcdet_trail.engine.dist_launch "${SCRIPT_DIR}/test.py" "$@"
