#!/usr/bin/env bash
# colcon-build tests/fake_franka_ws (test-only control_msgs / franka_msgs). Idempotent; used by run_tests.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
ws=tests/fake_franka_ws
stamp=.stamps/fake_franka_ws
want=$( (find $ws/src -type f | LC_ALL=C sort | xargs sha256sum; sha256sum requirements/lock.txt) | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -d $ws/install/control_msgs ]; then exit 0; fi
# shellcheck disable=SC1091
source .venv/bin/activate
python scripts/fix_ros_cmake_exports.py "$VIRTUAL_ENV" >/dev/null
echo "tests: colcon build of the test-only control_msgs / franka_msgs (first time: about a minute)"
mkdir -p $ws/log
cd $ws
if ! AMENT_PREFIX_PATH="$VIRTUAL_ENV" CMAKE_PREFIX_PATH="$VIRTUAL_ENV" \
     colcon --log-base log build --event-handlers console_cohesion- summary- > log/last_build.txt 2>&1; then
  tail -n 40 log/last_build.txt >&2
  echo "tests: colcon build of $ws failed; full log in $ws/log/last_build.txt" >&2
  exit 1
fi
cd - >/dev/null
mkdir -p .stamps && echo "$want" > "$stamp"
