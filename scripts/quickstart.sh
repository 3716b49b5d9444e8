#!/usr/bin/env bash
# The README's main job, end to end on a CPU: the paper's idea — pre-training without labels pays off when
# labels are scarce — in minutes.
#   1. install what is missing (scripts/setup_env.sh),
#   2. simulate a KITTI-format data set with the built-in LiDAR simulator (Car / Pedestrian / Cyclist): 80 frames,
#      the label-efficiency benchmark's fine-tuning set,
#   3. take the TraIL-Det backbone of the model zoo (model_zoo/second_tiny_trail_sim_kitti.pth.xz: pre-trained
#      without labels on 100 frames of another simulator seed by the command in its card, checked by sha256),
#      or pre-train it here with QUICKSTART_PRETRAIN=1 (the card's command, about 9 minutes more),
#   4. fine-tune SECOND (cfgs/kitti_models/second_tiny.yaml) on 20 % of the labels twice, from scratch and from
#      the pre-trained backbone (--pretrained_model), same seed, 400 steps, both at once on a core each, and
#      evaluate both (KITTI evaluator): with the defaults these are benchmarks/label_efficiency.py's runs of seed 0,
#   5. print a table shaped like the paper's Table 1 (3D AP R40, moderate mAP, TraIL-Det - scratch), the
#      benchmark's figures for the same settings, and save PNGs (bird's-eye views of both models against the
#      ground truth, loss curves, AP bars).
# The stages are pcdet_trail/engine/quickstart.py; each prints the command it runs, and a line before each
# stage shows the time spent and the time left. About 12 minutes on 2 idle CPU cores with the defaults (12 min 19 s
# measured on a fresh clone and venv, 2026-12-22);
# other jobs on the same cores slow it down a lot.
#
#   bash scripts/quickstart.sh
#
# Knobs (environment variables):
#   QUICKSTART_FRAMES=80            labelled frames simulated (half train, half val)
#   QUICKSTART_LABEL_RATIO=0.2      fraction of the training labels used for fine-tuning
#   QUICKSTART_FINETUNE_ITERS=400   optimiser steps of each fine-tuning
#   QUICKSTART_FINETUNE_EPOCHS=     epochs instead (over the labelled frames)
#   QUICKSTART_PRETRAIN=0           1: pre-train the backbone here instead of the model zoo entry
#   QUICKSTART_PRETRAIN_FRAMES=200  with QUICKSTART_PRETRAIN=1: unlabelled frames simulated (train half used)
#   QUICKSTART_PRETRAIN_EPOCHS=4    with QUICKSTART_PRETRAIN=1: TraIL-Det pre-training epochs (4 x 100 = 400 steps)
#   QUICKSTART_PRETRAIN_BATCH=1     with QUICKSTART_PRETRAIN=1: scenes per pre-training step (two views each)
#   QUICKSTART_PRETRAINED_CKPT=     another pre-trained checkpoint to fine-tune from
#   QUICKSTART_JOBS=2               fine-tunings at once (1: one after the other, all cores each)
#   QUICKSTART_BATCH=2              batch size
#   QUICKSTART_WORKERS=0            dataloader workers
#   QUICKSTART_SEED=0               simulator, label-subset and fine-tuning seed (same seed, same data)
#   QUICKSTART_PRECISION=auto       fine-tunings' arithmetic: auto (bf16 autocast on a CPU with AMX / AVX512-BF16,
#                                   else float32), fp32 or bf16; the line "arithmetic: ..." says which ran and why
#   QUICKSTART_VIS_FRAMES=4         val frames drawn as bird's-eye views
#   QUICKSTART_DATA=data/quickstart_kitti   where the data set goes (QUICKSTART_PRETRAIN=1: also <it>_unlabeled)
#   QUICKSTART_OUT=output/quickstart        experiment folder (finetune_scratch/, finetune_trail/, vis/, pretrain/)
#   QUICKSTART_RESUME=1             keep an earlier run's stages and checkpoints (default: start fresh)
#   QUICKSTART_SKIP_SETUP=1         do not run scripts/setup_env.sh first
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PY="${PYTHON:-python3}"
OUT="${QUICKSTART_OUT:-output/quickstart}"
START=$(date +%s)

if [[ "${QUICKSTART_SKIP_SETUP:-0}" != "1" ]]; then
  echo "==== [quickstart 0/4 | 0m00s elapsed] installing what is missing (scripts/setup_env.sh)"
  bash scripts/setup_env.sh
fi
if [[ "${QUICKSTART_RESUME:-0}" != "1" ]]; then
  rm -rf "${OUT}"
fi
EXTRA=()
[[ "${QUICKSTART_PRETRAIN:-0}" == "1" ]] && EXTRA+=(--pretrain)
[[ -n "${QUICKSTART_FINETUNE_EPOCHS:-}" ]] && EXTRA+=(--finetune_epochs "${QUICKSTART_FINETUNE_EPOCHS}")
[[ -n "${QUICKSTART_PRETRAINED_CKPT:-}" ]] && EXTRA+=(--pretrained_ckpt "${QUICKSTART_PRETRAINED_CKPT}")
exec "$PY" -m pcdet_trail.engine.quickstart \
  --data "${QUICKSTART_DATA:-data/quickstart_kitti}" --out "${OUT}" \
  --frames "${QUICKSTART_FRAMES:-80}" --seed "${QUICKSTART_SEED:-0}" \
  --label_ratio "${QUICKSTART_LABEL_RATIO:-0.2}" --finetune_iters "${QUICKSTART_FINETUNE_ITERS:-400}" \
  --pretrain_frames "${QUICKSTART_PRETRAIN_FRAMES:-200}" --pretrain_epochs "${QUICKSTART_PRETRAIN_EPOCHS:-4}" \
  --pretrain_batch "${QUICKSTART_PRETRAIN_BATCH:-1}" \
  --jobs "${QUICKSTART_JOBS:-2}" --batch "${QUICKSTART_BATCH:-2}" --workers "${QUICKSTART_WORKERS:-0}" \
  --vis_frames "${QUICKSTART_VIS_FRAMES:-4}" --precision "${QUICKSTART_PRECISION:-auto}" --start_time "${START}" ${EXTRA[@]+"${EXTRA[@]}"}
