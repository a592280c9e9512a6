#!/usr/bin/env bash
# Set up a virtual environment with everything coophaul needs (idempotent).
#   tools/setup.sh [VENV_DIR]       default: .venv
# torch is pinned to 2.13.0 (the CPU build); installing it first keeps pip from
# resolving a newer, multi-GB CUDA build for any package that asks for torch.
set -euo pipefail
venv="${1:-.venv}"
cd "$(dirname "$0")/.."
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --upgrade pip
"$venv/bin/python" -m pip install --quiet "torch==2.13.0"
"$venv/bin/python" -m pip install --quiet -e ".[dev,dask]"
echo "coophaul: environment ready in $venv"
