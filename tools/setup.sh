#!/usr/bin/env bash
# Set up a virtual environment with everything coophaul needs (idempotent).
#   tools/setup.sh [VENV_DIR]                 default: .venv
#   tools/setup.sh --onboard [VENV_DIR]       default: .venv-onboard: what a truck gets, the runtime alone
#                                             (pip install ".[onboard]", not editable, no torch)
# torch is pinned to 2.13.0 (the CPU build); installing it first keeps pip from
# resolving a newer, multi-GB CUDA build for any package that asks for torch.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ "${1:-}" = "--onboard" ]; then
  venv="${2:-.venv-onboard}"
  [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
  # built from a copy of the packaged files, so that setuptools' build/ scratch (here, in the copy) never ships a
  # file since deleted from the tree, and a build/ of the user's own is left alone
  src="$(mktemp -d)"
  trap 'rm -rf "$src"' EXIT
  cp -r pyproject.toml README.md onboard tools trainer firmware_sim "$src"/
  "$venv/bin/python" -m pip install --quiet "$src[onboard]"  # a local directory is reinstalled every time
  echo "coophaul: onboard-only environment ready in $venv"
  exit 0
fi
venv="${1:-.venv}"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --upgrade pip
# TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu takes the CPU build where the default index has only CUDA's
"$venv/bin/python" -m pip install --quiet "torch==2.13.0" ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"}
"$venv/bin/python" -m pip install --quiet -e ".[dev,dask,ros]"
echo "coophaul: environment ready in $venv"
