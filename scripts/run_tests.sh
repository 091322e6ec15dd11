#!/usr/bin/env bash
# Run the suite; pytest's exit code 5 ("no tests collected") is a failure here, never a pass.
set -uo pipefail
cd "$(dirname "$0")/.."
bash scripts/build_test_ws.sh || exit 1
export KALM_EXTRA_WORKSPACES="$PWD/tests/fake_franka_ws/install"
# shellcheck disable=SC1091
source scripts/env.sh
# Test files run on KALM_TEST_WORKERS pytest-xdist workers (default 2: most graph tests wait on processes and DDS
# discovery, so two workers fill the 2 cores); a file stays on one worker, so module fixtures are built once. Each
# worker takes its own ROS domains (tests/conftest.py, tests/ros_harness.py). KALM_TEST_WORKERS=0: one process.
workers="${KALM_TEST_WORKERS:-2}"
parallel=()
[ "$workers" != 0 ] && parallel=(-n "$workers" --dist loadfile)
python -m pytest "${parallel[@]}" "${@:-tests}" -q
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "run_tests: pytest collected no tests: treating as failure" >&2
  exit 1
fi
exit "$rc"
