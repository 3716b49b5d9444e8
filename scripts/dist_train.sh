#!/usr/bin/env bash
# Distributed training on torchrun, as OpenPCDet's scripts/dist_train.sh / torch_train.sh.
#
#   bash scripts/dist_train.sh NGPUS [train.py arguments...]
#   bash scripts/dist_train.sh 4 --cfg_file cfgs/kitti_models/second.yaml --batch_size 16
#
# NGPUS processes are started on this node: one per GPU with NCCL, or, on a machine without CUDA, NGPUS CPU
# processes with Gloo (each gets OMP_NUM_THREADS=1 from torchrun unless set). --batch_size is the total over
# all processes. A random free port is picked for the rendezvous (set MASTER_PORT to choose it).
#
# Multi-node: run the same command on every node with
#   NNODES=<nodes> NODE_RANK=<0..nodes-1> MASTER_ADDR=<node 0 host> MASTER_PORT=<port> \
#     bash scripts/dist_train.sh NGPUS ...
# which becomes torchrun --nnodes=$NNODES --node_rank=$NODE_RANK --master_addr=$MASTER_ADDR
#   --master_port=$MASTER_PORT.
# Extra torchrun options can be given in TORCHRUN_ARGS (e.g. TORCHRUN_ARGS="--max_restarts=3").
set -euo pipefail
SCRIPT_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
PYTHON="${PYTHON:-python}"
if [[ $# -lt 1 || "$1" == "-h" || "$1" == "--help" ]]; then
  sed -n '2,/^set -euo/p' "${BASH_SOURCE[0]}" | sed '$d' | sed 's/^# \{0,1\}//'
  [[ $# -ge 1 ]] && exit 0 || exit 2
fi
exec "${PYTHON}" -m pcdet_trail.engine.dist_launch "${SCRIPT_DIR}/train.py" "$@"
