#!/usr/bin/env bash
# colcon-build ros2_ws (kalm_msgs interfaces, kalm_bringup) against the venv's ROS 2 wheels. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
stamp=.stamps/ros2_ws
want=$( (find ros2_ws/src -type f -not -name '*.pyc' | LC_ALL=C sort | xargs sha256sum; sha256sum requirements/lock.txt) | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -d ros2_ws/install/kalm_msgs ]; then exit 0; fi
# shellcheck disable=SC1091
source .venv/bin/activate
python scripts/fix_ros_cmake_exports.py "$VIRTUAL_ENV" >/dev/null
echo "setup: colcon build of ros2_ws (first time: about a minute)"
start=$(date +%s)
cd ros2_ws
if ! AMENT_PREFIX_PATH="$VIRTUAL_ENV" CMAKE_PREFIX_PATH="$VIRTUAL_ENV" \
     colcon --log-base log build --event-handlers console_cohesion- summary- > log/last_build.txt 2>&1; then
  tail -n 40 log/last_build.txt >&2
  echo "setup: colcon build failed; full log in ros2_ws/log/last_build.txt" >&2
  exit 1
fi
cd ..
mkdir -p .stamps && echo "$want" > "$stamp"
echo "setup: ros2_ws built in $(( $(date +%s) - start )) s"
