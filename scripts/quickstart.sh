#!/usr/bin/env bash
# The README's main job, end to end on a CPU: the paper's idea — pre-training without labels pays off when
# labels are scarce — in minutes.
#   1. install what is missing (scripts/setup_env.sh),
#   2. simulate a KITTI-format data set with the built-in LiDAR simulator (Car / Pedestrian / Cyclist),
#   3. pre-train SECOND's backbone with TraIL-Det on its training frames, labels unused,
#   4. fine-tune SECOND (cfgs/kitti_models/second_tiny.yaml) on 20 % of the labels twice, from scratch and from
#      the pre-trained checkpoint (--pretrained_model), same seed, and evaluate both (KITTI evaluator),
#   5. print a table shaped like the paper's Table 1 (3D AP R40, moderate mAP, TraIL-Det - scratch) and save
#      PNGs (bird's-eye views of both models against the ground truth, loss curves, AP bars).
# The stages are pcdet_trail/engine/quickstart.py; each prints the command it runs, and a line before each
# stage shows the time spent and the time left. About 10 minutes on 2 idle CPU cores with the defaults
# (9 min 37 s measured); other jobs on the same cores slow it down a lot (PyTorch's 2-thread kernels).
#
#   bash scripts/quickstart.sh
#
# Knobs (environment variables):
#   QUICKSTART_FRAMES=40            labelled frames simulated (half train, half val)
#   QUICKSTART_LABEL_RATIO=0.2      fraction of the training labels used for fine-tuning
#   QUICKSTART_PRETRAIN_EPOCHS=16   TraIL-Det pre-training epochs over the 20 training frames (160 iterations)
#   QUICKSTART_FINETUNE_EPOCHS=100  fine-tuning epochs over the 4 labelled frames (200 iterations)
#   QUICKSTART_BATCH=2              batch size
#   QUICKSTART_WORKERS=0            dataloader workers
#   QUICKSTART_SEED=0               simulator and label-subset seed (same seed, same data)
#   QUICKSTART_VIS_FRAMES=4         val frames drawn as bird's-eye views
#   QUICKSTART_DATA=data/quickstart_kitti   where the data set goes
#   QUICKSTART_OUT=output/quickstart        experiment folder (pretrain/, finetune_scratch/, finetune_trail/, vis/)
#   QUICKSTART_RESUME=1             keep an earlier run's stages and checkpoints (default: start fresh)
#   QUICKSTART_SKIP_SETUP=1         do not run scripts/setup_env.sh first
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PY="${PYTHON:-python3}"
OUT="${QUICKSTART_OUT:-output/quickstart}"
START=$(date +%s)

if [[ "${QUICKSTART_SKIP_SETUP:-0}" != "1" ]]; then
  echo "==== [quickstart 0/5 | 0m00s elapsed] installing what is missing (scripts/setup_env.sh)"
  bash scripts/setup_env.sh
fi
if [[ "${QUICKSTART_RESUME:-0}" != "1" ]]; then
  rm -rf "${OUT}"
fi
exec "$PY" -m pcdet_trail.engine.quickstart \
  --data "${QUICKSTART_DATA:-data/quickstart_kitti}" --out "${OUT}" \
  --frames "${QUICKSTART_FRAMES:-40}" --seed "${QUICKSTART_SEED:-0}" \
  --label_ratio "${QUICKSTART_LABEL_RATIO:-0.2}" \
  --pretrain_epochs "${QUICKSTART_PRETRAIN_EPOCHS:-16}" --finetune_epochs "${QUICKSTART_FINETUNE_EPOCHS:-100}" \
  --batch "${QUICKSTART_BATCH:-2}" --workers "${QUICKSTART_WORKERS:-0}" \
  --vis_frames "${QUICKSTART_VIS_FRAMES:-4}" --start_time "${START}"
