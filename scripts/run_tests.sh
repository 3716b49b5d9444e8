#!/usr/bin/env bash
# Set up (idempotent) and run the test suite on the CPU. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup_env.sh --test
PY="${PYTHON:-python3}"
exec "$PY" -m pytest tests -q -p no:cacheprovider "$@"
