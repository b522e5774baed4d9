#!/usr/bin/env bash
# Create .venv and install torchhand with its test tools.
# torch is installed first only when the environment has none: pinned to the release we test (on our CPU
# machines that pin resolves to a local CPU build in seconds; elsewhere pip picks the platform's usual build,
# CUDA included). An environment that already has torch keeps it.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
if ! .venv/bin/python -c "import torch" >/dev/null 2>&1; then
  .venv/bin/python -m pip install -q "torch==2.13.0" 2>&1 | grep -v "^WARNING: Location" || true
fi
.venv/bin/python -m pip install -q -e ".[dev,view]" 2>&1 | grep -v "^WARNING: Location" || true
.venv/bin/python -c "import torchhand, torch, kornia, pytorch_kinematics, h5py; print('torchhand', torchhand.__version__, 'torch', torch.__version__)"
