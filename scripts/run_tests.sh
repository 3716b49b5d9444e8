#!/usr/bin/env bash
# Set up (idempotent) and run the test suite on the CPU. Extra arguments go to pytest.
#   bash scripts/run_tests.sh              # the whole suite
#   bash scripts/run_tests.sh --no-numba   # the subset that exercises numba's absence: the op tests and the
#                                          # KITTI evaluator with PCDET_TRAIL_NO_NUMBA=1 (the CPU torch paths)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup_env.sh --test
PY="${PYTHON:-python3}"
if [[ "${1:-}" == "--no-numba" ]]; then
  shift
  PCDET_TRAIL_NO_NUMBA=1 exec "$PY" -m pytest tests/ops tests/datasets/test_kitti_eval.py -q -p no:cacheprovider "$@"
fi
exec "$PY" -m pytest tests -q -p no:cacheprovider "$@"
