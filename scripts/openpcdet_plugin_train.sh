#!/usr/bin/env bash
# TraIL-Det inside an existing OpenPCDet install: OpenPCDet's own tools/train.py, TrailPretrain registered first.
#
#   OPENPCDET_ROOT=/path/to/OpenPCDet bash scripts/openpcdet_plugin_train.sh [tools/train.py arguments...]
#   OPENPCDET_ROOT=~/OpenPCDet bash scripts/openpcdet_plugin_train.sh --cfg_file cfgs/trail_models/second_kitti.yaml \
#       --set DATA_CONFIG.DATA_PATH ../data/kitti
#
# Runs from $OPENPCDET_ROOT/tools as OpenPCDet's own commands do (relative paths are relative to tools/; cfgs
# not found there are taken from this project). Same as
#   cd $OPENPCDET_ROOT/tools && python -m pcdet_trail.openpcdet train.py ARGS
# Fine-tune afterwards with OpenPCDet alone: python train.py --cfg_file cfgs/kitti_models/second.yaml
#   --pretrained_model ../output/trail_models/second_kitti/default/ckpt/checkpoint_epoch_50.pth
set -euo pipefail
PYTHON="${PYTHON:-python}"
if [[ "${1:-}" == "-h" || "${1:-}" == "--help" ]]; then
  sed -n '2,/^set -euo/p' "${BASH_SOURCE[0]}" | sed '$d' | sed 's/^# \{0,1\}//'
  exit 0
fi
TOOLS="${OPENPCDET_ROOT:-}/tools"
if [[ -z "${OPENPCDET_ROOT:-}" || ! -f "${TOOLS}/train.py" ]]; then
  echo "openpcdet_plugin_train.sh: set OPENPCDET_ROOT to an OpenPCDet checkout (expected \$OPENPCDET_ROOT/tools/train.py, got '${TOOLS}/train.py')" >&2
  exit 2
fi
cd "${TOOLS}"
exec "${PYTHON}" -m pcdet_trail.openpcdet train.py "$@"
