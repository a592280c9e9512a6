#!/usr/bin/env bash
# tf2_msgs (its TFMessage, the type of /tf) built with ROS 2's own generators and installed into a venv that
# holds the ROS 2 wheels (tools/setup.sh runs it; idempotent). There is no wheel of it beside the others, so the
# package in tools/monitor/ros_tf2_msgs is built the way colcon would build it: rosidl_generate_interfaces, every
# typesupport, the Python bindings. Needs cmake and a C/C++ compiler; the generators come from the ros extra.
#   tools/monitor/build_tf2_msgs.sh [VENV_DIR]     default: .venv
set -euo pipefail
venv="$(cd "${1:-.venv}" && pwd)"
cd "$(dirname "$0")"
if (cd / && "$venv/bin/python" -c "import tf2_msgs.msg") >/dev/null 2>&1; then
  exit 0
fi
for tool in cmake c++ cc; do
  if ! command -v "$tool" >/dev/null; then
    echo "coophaul: $tool not found: tf2_msgs is not built, so \`coophaul monitor\` publishes no /tf" \
      "(install cmake and a C/C++ compiler, then run $0 $venv)" >&2
    exit 1
  fi
done
build="$(mktemp -d)"
trap 'rm -rf "$build"' EXIT
log="$build/build.log"
generator=()
if command -v ninja >/dev/null; then
  generator=(-G Ninja)
fi
if ! (export PATH="$venv/bin:$PATH" AMENT_PREFIX_PATH="$venv" CMAKE_PREFIX_PATH="$venv"
      cmake -S ros_tf2_msgs -B "$build" "${generator[@]}" -DCMAKE_INSTALL_PREFIX="$venv" -DPython3_EXECUTABLE="$venv/bin/python" \
        -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release
      cmake --build "$build" --parallel 2
      cmake --install "$build") >"$log" 2>&1; then
  tail -n 30 "$log" >&2
  echo "coophaul: building tf2_msgs failed (above)" >&2
  exit 1
fi
(cd / && "$venv/bin/python" -c "import tf2_msgs.msg")
echo "coophaul: tf2_msgs built into $venv"
