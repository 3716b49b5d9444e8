#!/usr/bin/env bash
# The README's main job, end to end on a CPU: simulate a KITTI-format data set with the built-in LiDAR
# simulator, train SECOND (cfgs/kitti_models/second_tiny.yaml) with the training engine, evaluate it with the
# KITTI evaluator (OpenPCDet's AP table and the moderate mAP), and save PNGs: bird's-eye views of predictions
# against ground truth for a few frames, and the loss curve. With the defaults (16 training frames, 40 epochs =
# 320 iterations of about 1 s each on 2 idle CPU cores) it takes about 10 minutes; progress bars show the
# speed and the time left. Other jobs on the same cores slow it down a lot (PyTorch's 2-thread kernels).
#
#   bash scripts/quickstart.sh
#
# Knobs (environment variables):
#   QUICKSTART_FRAMES=32     labelled frames simulated (half train, half val)
#   QUICKSTART_EPOCHS=40     training epochs
#   QUICKSTART_BATCH=2       batch size
#   QUICKSTART_WORKERS=1     dataloader workers
#   QUICKSTART_SEED=0        simulator seed (same seed, same data)
#   QUICKSTART_VIS_FRAMES=4  frames drawn as bird's-eye views
#   QUICKSTART_DATA=data/quickstart_kitti          where the data set goes
#   QUICKSTART_OUT=output/kitti_models/second_tiny/quickstart   the experiment folder (ckpt/, eval/, vis/, ...)
#   QUICKSTART_RESUME=1      keep an earlier run's checkpoints and resume (default: start fresh)
#   QUICKSTART_SKIP_SETUP=1  do not run scripts/setup_env.sh first
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PY="${PYTHON:-python3}"
FRAMES="${QUICKSTART_FRAMES:-32}"
EPOCHS="${QUICKSTART_EPOCHS:-40}"
BATCH="${QUICKSTART_BATCH:-2}"
WORKERS="${QUICKSTART_WORKERS:-1}"
SEED="${QUICKSTART_SEED:-0}"
VIS_FRAMES="${QUICKSTART_VIS_FRAMES:-4}"
DATA="${QUICKSTART_DATA:-data/quickstart_kitti}"
OUT="${QUICKSTART_OUT:-output/kitti_models/second_tiny/quickstart}"
CFG="cfgs/kitti_models/second_tiny.yaml"
START=$(date +%s)

step() { echo; echo "==== [quickstart $(( $(date +%s) - START ))s] $*"; }

if [[ "${QUICKSTART_SKIP_SETUP:-0}" != "1" ]]; then
  step "installing dependencies (scripts/setup_env.sh)"
  bash scripts/setup_env.sh
fi

STAMP="frames=${FRAMES} seed=${SEED}"
if [[ -f "${DATA}/kitti_infos_val.pkl" && "$(cat "${DATA}/.quickstart_stamp" 2>/dev/null)" == "${STAMP}" ]]; then
  step "simulated KITTI data set already in ${DATA} (${STAMP})"
else
  step "simulating ${FRAMES} KITTI-format frames into ${DATA} and creating the info files"
  rm -rf "${DATA}"
  "$PY" -m pcdet_trail.datasets.synthetic --out "${DATA}" --format kitti --frames "${FRAMES}" --seed "${SEED}" \
    --create_infos
  echo "${STAMP}" > "${DATA}/.quickstart_stamp"
fi

if [[ "${QUICKSTART_RESUME:-0}" != "1" ]]; then
  rm -rf "${OUT}"
fi
step "training SECOND (${CFG}) for ${EPOCHS} epochs, then evaluating on the val split"
"$PY" scripts/train.py --cfg_file "${CFG}" --output_dir "${OUT}" --epochs "${EPOCHS}" --batch_size "${BATCH}" \
  --workers "${WORKERS}" --fix_random_seed --logger_iter_interval 10 --set DATA_CONFIG.DATA_PATH "$(realpath "${DATA}")"

RESULT_DIR="${OUT}/eval/eval_with_train/epoch_${EPOCHS}/val"
step "saving bird's-eye views of ${VIS_FRAMES} val frames and the loss curve"
"$PY" -m pcdet_trail.engine.visualization --cfg_file "${CFG}" --result_pkl "${RESULT_DIR}/result.pkl" \
  --tb_dir "${OUT}/tensorboard" --out_dir "${OUT}/vis" --num_frames "${VIS_FRAMES}" \
  --set DATA_CONFIG.DATA_PATH "$(realpath "${DATA}")"

step "KITTI evaluation of epoch ${EPOCHS} (OpenPCDet's AP table)"
cat "${RESULT_DIR}/result.txt"
echo
"$PY" - "${RESULT_DIR}/result.txt" <<'PYEOF'
import sys
from pcdet_trail.engine.eval_utils import kitti_summary_line
print(kitti_summary_line(open(sys.argv[1]).read(), ["Car", "Pedestrian", "Cyclist"]))
PYEOF
step "done in $(( $(date +%s) - START )) s: checkpoints ${OUT}/ckpt, evaluation ${RESULT_DIR}, PNGs ${OUT}/vis"
