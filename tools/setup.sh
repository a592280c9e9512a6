#!/usr/bin/env bash
# Set up a virtual environment with everything coophaul needs (idempotent).
#   tools/setup.sh [VENV_DIR]                 default: .venv
#   tools/setup.sh --onboard [VENV_DIR]       default: .venv-onboard: what a truck gets, the runtime alone
#                                             (packaging/onboard: onboard/ only, not editable, no torch), pure Python
#   tools/setup.sh --onboard-wheel [DIR]      default: dist: that install as a wheel, to copy to a truck
# torch is pinned to 2.13.0 (the CPU build); installing it first keeps pip from
# resolving a newer, multi-GB CUDA build for any package that asks for torch.
# A new venv is made with $PYTHON if set, else python3.11 where there is one (the ROS 2 wheels are cp311
# only), else python3; on another Python the ros extra (coophaul monitor) is left out, saying so.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -n "${PYTHON:-}" ]; then
  py="$PYTHON"
elif python3.11 -c "" >/dev/null 2>&1; then  # (a pyenv shim of a version not selected fails here)
  py=python3.11
else
  py=python3
fi
if [ "${1:-}" = "--onboard" ] || [ "${1:-}" = "--onboard-wheel" ]; then
  # built from a copy of onboard/ and its own project file, so that the truck gets the runtime and nothing else
  # of this tree, setuptools' build/ scratch (in the copy) never ships a file since deleted, and a build/ of the
  # user's own is left alone
  src="$(mktemp -d)"
  trap 'rm -rf "$src"' EXIT
  cp -r packaging/onboard/pyproject.toml onboard "$src"/
  find "$src" -name __pycache__ -prune -exec rm -rf {} +
  if [ "$1" = "--onboard-wheel" ]; then
    out="${2:-dist}"
    mkdir -p "$out"
    "$py" -m pip wheel --quiet --no-deps --wheel-dir "$out" "$src"
    echo "coophaul: the truck's wheel is in $out (pip install it on the truck)"
    exit 0
  fi
  venv="${2:-.venv-onboard}"
  [ -x "$venv/bin/python" ] || "$py" -m venv "$venv"
  "$venv/bin/python" -m pip install --quiet "$src"  # (reinstalled every time: a local directory)
  echo "coophaul: onboard-only environment ready in $venv"
  exit 0
fi
venv="${1:-.venv}"
if [ ! -x "$venv/bin/python" ]; then
  "$py" -m venv "$venv"
fi
extras="dev,dask,ros"
if ! "$venv/bin/python" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
  extras="dev,dask"
  echo "coophaul: $("$venv/bin/python" -V): the ROS 2 wheels are for Python 3.11 only, so \`coophaul monitor\` and" \
       "its tests are left out (PYTHON=python3.11 tools/setup.sh NEW_VENV includes them)" >&2
fi
"$venv/bin/python" -m pip install --quiet --upgrade pip
# TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu takes the CPU build where the default index has only CUDA's
"$venv/bin/python" -m pip install --quiet "torch==2.13.0" ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"}
"$venv/bin/python" -m pip install --quiet -e ".[$extras]"
if [ "$extras" = "dev,dask,ros" ] && ! bash tools/monitor/build_tf2_msgs.sh "$venv"; then
  echo "coophaul: going on without tf2_msgs: \`coophaul monitor\` refuses to start until it is built" >&2
fi
echo "coophaul: environment ready in $venv"
