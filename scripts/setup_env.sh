#!/usr/bin/env bash
# Install pcdet-trail and its dependencies into the current Python, safely on a machine without torch:
# a missing torch is installed as the pinned CPU build first, so no resolver ever pulls a multi-GB CUDA wheel.
#   bash scripts/setup_env.sh            # runtime dependencies
#   bash scripts/setup_env.sh --test     # + pytest and the optional test oracles (spconv, shapely, PDD)
# Python >= 3.10 (torch==2.13.0 has no wheel for 3.9); numba is installed when this Python has a wheel of it
# (an accelerator: without it the CPU ops run their torch paths).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PY="${PYTHON:-python3}"
MIN_PYTHON="3.10"

# Before any pip: an unsupported Python gets one clear line, not a resolver error.
PY_VERSION="$("$PY" -c 'import sys; print("%d.%d.%d" % sys.version_info[:3])' 2>/dev/null)" || {
  echo "[setup_env] error: cannot run '$PY' (set PYTHON to a Python >= ${MIN_PYTHON})" >&2; exit 1; }
if [[ "$(printf '%s\n%s\n' "$MIN_PYTHON" "$PY_VERSION" | sort -V | head -n 1)" != "$MIN_PYTHON" ]]; then
  echo "[setup_env] error: Python ${PY_VERSION} is not supported: pcdet-trail needs Python >= ${MIN_PYTHON} (torch==2.13.0 has no wheels for older Pythons); set PYTHON to a newer interpreter" >&2
  exit 1
fi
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
for mod in ("numpy", "easydict", "yaml", "scipy", "sklearn", "tqdm", "matplotlib", "google.protobuf"):
    ok = ok and importlib.util.find_spec(mod) is not None
sys.exit(0 if ok else 1)
PYEOF
then
  echo "[setup_env] installing pcdet-trail (editable) and its dependencies"
  "${PIP[@]}" -e .
fi

# numba: optional accelerator of the CPU ops (often months behind new Python releases).
"$PY" -c "import numba" >/dev/null 2>&1 || "${PIP[@]}" "numba>=0.57" \
  || echo "[setup_env] numba unavailable for Python ${PY_VERSION}: CPU ops will run their (slower) torch paths"
# google-crc32c: the C CRC-32C of raw Waymo records (fallback: numpy)
"$PY" -c "import google_crc32c" >/dev/null 2>&1 || "${PIP[@]}" "google-crc32c>=1.5" \
  || echo "[setup_env] google-crc32c unavailable: raw Waymo records are checked by the numpy CRC-32C"

if [[ "${1:-}" == "--test" ]]; then
  "$PY" -c "import pytest, shapely" >/dev/null 2>&1 || "${PIP[@]}" "pytest>=7" "shapely>=2.0"
  # Optional oracles: tests that use them are skipped (and say so) where they cannot be installed.
  "$PY" -c "import spconv.pytorch" >/dev/null 2>&1 || "${PIP[@]}" "spconv==2.3.8" \
    || echo "[setup_env] spconv oracle unavailable: its comparison tests will be skipped"
  "$PY" -c "import amd" >/dev/null 2>&1 || "${PIP[@]}" "average-minimum-distance" \
    || echo "[setup_env] average-minimum-distance oracle unavailable: its tests will be skipped"
  "$PY" -c "import pypcd4, laspy" >/dev/null 2>&1 || "${PIP[@]}" "pypcd4" "laspy" \
    || echo "[setup_env] pypcd4/laspy unavailable: the .pcd/.las reader tests will be skipped"
  # A headless browser for tests/engine/test_viewer3d.py (Debian's chromium-headless-shell), only as root with
  # apt; never fatal: without it that test is skipped and says so.
  if ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-headless-shell >/dev/null 2>&1; then
    if [[ "$(id -u)" == "0" ]] && command -v apt-get >/dev/null 2>&1; then
      { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
          chromium-headless-shell; } >/dev/null 2>&1 \
        || echo "[setup_env] chromium unavailable: the 3D viewer's browser test will be skipped"
    else
      echo "[setup_env] no chromium (needs root and apt-get to install): the 3D viewer's browser test will be skipped"
    fi
  fi
fi
