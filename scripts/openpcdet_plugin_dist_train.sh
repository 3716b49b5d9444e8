#!/usr/bin/env bash
# Distributed TraIL-Det pre-training inside OpenPCDet, beside its tools/scripts/dist_train.sh.
#
#   OPENPCDET_ROOT=/path/to/OpenPCDet bash scripts/openpcdet_plugin_dist_train.sh NGPUS [tools/train.py arguments...]
#   OPENPCDET_ROOT=~/OpenPCDet bash scripts/openpcdet_plugin_dist_train.sh 8 --cfg_file cfgs/trail_models/second_kitti.yaml
#
# As OpenPCDet's dist_train.sh: NGPUS processes on this node, a free rendezvous port (set PORT to choose it),
# `train.py --launcher pytorch`; each process runs `python -m pcdet_trail.openpcdet train.py ...` (torchrun -m)
# from $OPENPCDET_ROOT/tools, so TrailPretrain and the paired-view datasets are registered in every rank.
# Extra torchrun options in TORCHRUN_ARGS.
set -euo pipefail
PYTHON="${PYTHON:-python}"
if [[ $# -lt 1 || "$1" == "-h" || "$1" == "--help" ]]; then
  sed -n '2,/^set -euo/p' "${BASH_SOURCE[0]}" | sed '$d' | sed 's/^# \{0,1\}//'
  [[ $# -ge 1 ]] && exit 0 || exit 2
fi
TOOLS="${OPENPCDET_ROOT:-}/tools"
if [[ -z "${OPENPCDET_ROOT:-}" || ! -f "${TOOLS}/train.py" ]]; then
  echo "openpcdet_plugin_dist_train.sh: set OPENPCDET_ROOT to an OpenPCDet checkout (expected \$OPENPCDET_ROOT/tools/train.py, got '${TOOLS}/train.py')" >&2
  exit 2
fi
NGPUS="$1"
shift
if ! [[ "${NGPUS}" =~ ^[1-9][0-9]*$ ]]; then
  echo "openpcdet_plugin_dist_train.sh: NGPUS must be a positive integer, got '${NGPUS}'" >&2
  exit 2
fi
PORT="${PORT:-$("${PYTHON}" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}"
cd "${TOOLS}"
# shellcheck disable=SC2086
exec "${PYTHON}" -m torch.distributed.run --nproc_per_node="${NGPUS}" --rdzv_endpoint="localhost:${PORT}" \
  ${TORCHRUN_ARGS:-} -m pcdet_trail.openpcdet train.py --launcher pytorch "$@"
