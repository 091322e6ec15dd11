#!/usr/bin/env bash
# Run the suite; pytest's exit code 5 ("no tests collected") is a failure here, never a pass.
set -uo pipefail
cd "$(dirname "$0")/.."
bash scripts/build_test_ws.sh || exit 1
export KALM_EXTRA_WORKSPACES="$PWD/tests/fake_franka_ws/install"
# shellcheck disable=SC1091
source scripts/env.sh
python -m pytest "${@:-tests}" -q
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "run_tests: pytest collected no tests: treating as failure" >&2
  exit 1
fi
exit "$rc"
