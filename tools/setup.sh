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
# Packages go in with uv (the one on PATH or in .venv, or one pip puts in the venv), which resolves as pip does and installs
# several times faster; with COOPHAUL_PIP=1, or where uv cannot be had, with pip. uv does not read pip's
# configuration, so pip's find-links, extra indexes and constraints are handed to it (UV_* set by the user win).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -n "${PYTHON:-}" ]; then
  py="$PYTHON"
elif python3.11 -c "" >/dev/null 2>&1; then  # (a pyenv shim of a version not selected fails here)
  py=python3.11
else
  py=python3
fi
pip_setting() {  # the value pip would use for one setting, or nothing (pip lists its PIP_* variables first)
  "$1" -m pip config list 2>/dev/null | sed -n "s/^[^.]*\.$2='\(.*\)'\$/\1/p" | head -n 1
}
uv=""
installer() {  # choose how to install into the venv "$1": sets uv, or leaves it empty for pip
  [ "${COOPHAUL_PIP:-}" = "1" ] && return 0
  if command -v uv >/dev/null; then
    uv="$(command -v uv)"
  elif [ -x .venv/bin/uv ]; then  # the development venv's (so the truck's venv is not given one)
    uv="$(pwd)/.venv/bin/uv"
  elif "$1/bin/python" -m pip install --quiet uv >/dev/null 2>&1; then
    uv="$1/bin/uv"
  else
    return 0
  fi
  local links index extra constraint
  links="$(pip_setting "$1/bin/python" find-links)"
  index="$(pip_setting "$1/bin/python" index-url)"
  extra="$(pip_setting "$1/bin/python" extra-index-url)"
  constraint="$(pip_setting "$1/bin/python" constraint)"
  [ -n "$links" ] && export UV_FIND_LINKS="${UV_FIND_LINKS:-$(echo $links | tr ' ' ',')}"
  [ -n "$index" ] && export UV_INDEX_URL="${UV_INDEX_URL:-$index}"
  [ -n "$extra" ] && export UV_EXTRA_INDEX_URL="${UV_EXTRA_INDEX_URL:-$(echo $extra)}"
  [ -n "$constraint" ] && export UV_CONSTRAINT="${UV_CONSTRAINT:-$(echo $constraint)}"
  export UV_INDEX_STRATEGY="${UV_INDEX_STRATEGY:-unsafe-best-match}"  # pip's rule: the best version on any index
}
install() {  # install "$@" into the venv "$venv"
  if [ -n "$uv" ]; then
    "$uv" pip install --quiet --python "$venv/bin/python" "$@"
  else
    "$venv/bin/python" -m pip install --quiet "$@"
  fi
}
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
  installer "$venv"
  # (reinstalled every time: a local directory)
  if [ -n "$uv" ]; then install --reinstall-package coophaul-onboard "$src"; else install "$src"; fi
  # bytecode compiled here, as pip does and uv does not: a truck that compiles pymavlink's 2 MB dialect at every
  # start (PYTHONDONTWRITEBYTECODE, or a read-only install) keeps that compile's memory for the rest of its run
  "$venv/bin/python" -m compileall -q -j 0 "$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')" >/dev/null || true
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
installer "$venv"
[ -n "$uv" ] || "$venv/bin/python" -m pip install --quiet --upgrade pip
# TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu takes the CPU build where the default index has only CUDA's
install "torch==2.13.0" ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"}
install -e ".[$extras]"
if [ "$extras" = "dev,dask,ros" ] && ! bash tools/monitor/build_tf2_msgs.sh "$venv"; then
  echo "coophaul: going on without tf2_msgs: \`coophaul monitor\` refuses to start until it is built" >&2
fi
echo "coophaul: environment ready in $venv"
