#!/usr/bin/env bash
# Install pcdet-trail and its dependencies into the current Python, safely on a machine without torch:
# a missing torch is installed as the pinned CPU build first, so no resolver ever pulls a multi-GB CUDA wheel.
#   bash scripts/setup_env.sh            # runtime dependencies
#   bash scripts/setup_env.sh --test     # + pytest and the optional test oracles (spconv, shapely, PDD)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PY="${PYTHON:-python3}"
TORCH_PIN="${PCDET_TRAIL_TORCH:-torch==2.13.0}"
PIP=("$PY" -m pip install --disable-pip-version-check -q)

if ! "$PY" -c "import torch" >/dev/null 2>&1; then
  echo "[setup_env] torch not found: installing ${TORCH_PIN} (CPU build)"
  "${PIP[@]}" "${TORCH_PIN}"
fi

REPO="$(pwd)"
# Checked from another folder, so the checkout itself on sys.path cannot hide a missing or foreign install.
if ! (cd / && "$PY" - "$REPO" <<'PYEOF') >/dev/null 2>&1
import importlib.util, pathlib, sys
spec = importlib.util.find_spec("pcdet_trail")
ok = spec is not None and pathlib.Path(spec.origin).resolve().parent == pathlib.Path(sys.argv[1], "pcdet_trail").resolve()
for mod in ("numpy", "easydict", "yaml", "scipy", "sklearn", "numba", "tqdm", "matplotlib"):
    ok = ok and importlib.util.find_spec(mod) is not None
sys.exit(0 if ok else 1)
PYEOF
then
  echo "[setup_env] installing pcdet-trail (editable) and its dependencies"
  "${PIP[@]}" -e .
fi

if [[ "${1:-}" == "--test" ]]; then
  "$PY" -c "import pytest, shapely" >/dev/null 2>&1 || "${PIP[@]}" "pytest>=7" "shapely>=2.0"
  # Optional oracles: tests that use them are skipped (and say so) where they cannot be installed.
  "$PY" -c "import spconv.pytorch" >/dev/null 2>&1 || "${PIP[@]}" "spconv==2.3.8" \
    || echo "[setup_env] spconv oracle unavailable: its comparison tests will be skipped"
  "$PY" -c "import amd" >/dev/null 2>&1 || "${PIP[@]}" "average-minimum-distance" \
    || echo "[setup_env] average-minimum-distance oracle unavailable: its tests will be skipped"
fi
