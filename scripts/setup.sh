#!/usr/bin/env bash
# Installs torchrl_flowvla into the current Python environment.
# - Installs the local CPU wheel torch==2.13.0 only when no torch is importable;
#   an installed torch (CPU or CUDA) is kept as it is.
# - Then installs the package in editable mode with the dev, mnist, serve, ray, lerobot and vlm extras, and
#   openpi-client (for the server tests) without its numpy<2 pin.
# - With --with-libero, also builds .venv-libero for real LIBERO (scripts/setup_libero.sh).
set -euo pipefail
PY="${PYTHON:-python3}"
cd "$(dirname "$0")/.."
if ! "$PY" -c "import torch" >/dev/null 2>&1; then
    echo "[setup] no torch found: installing torch==2.13.0"
    "$PY" -m pip install -q "torch==2.13.0"
else
    echo "[setup] keeping installed torch $("$PY" -c 'import torch; print(torch.__version__)')"
fi
"$PY" -m pip install -q -e ".[dev,mnist,serve,ray,lerobot,vlm]"
# openpi-client (the tests' real OpenPI client) pins numpy<2 but runs on numpy 2: installing
# it with its dependencies would downgrade numpy, so it comes without them (dm-tree,
# websockets, msgpack and pillow are already here).
"$PY" -m pip install -q --no-deps "openpi-client==0.1.2"
if [ "${1:-}" = "--with-libero" ]; then
    bash scripts/setup_libero.sh  # real LIBERO in its own venv (mujoco<4): .venv-libero
fi
echo "[setup] done"
