#!/usr/bin/env bash
# Install the KALM cell on a robot PC with apt ROS 2 Jazzy (docs/robot.md), or in the Docker image (Dockerfile):
# the same steps, so the two cannot drift (tests/test_robot_pc.py runs `build` here, tests/test_dockerfile.py
# checks that the image runs these steps with the entrypoint's paths).
#
#   scripts/robot_pc.sh all VENV          # everything below, in order
#   scripts/robot_pc.sh venv VENV         # python3 -m venv --system-site-packages VENV + the lock, minus apt's ROS
#   scripts/robot_pc.sh project VENV      # the KALM packages into VENV (editable: this checkout)
#   scripts/robot_pc.sh franka_msgs       # franka_msgs from franka_ros2 $FRANKA_ROS2_TAG into ros2_ws/src when
#                                         # the distribution has none (no apt release for Jazzy)
#   scripts/robot_pc.sh build VENV [colcon args]   # colcon build of ros2_ws with the distribution's colcon, then
#                                                  # every node executable must start (--help) under VENV
#
# Run with apt ROS sourced (`source /opt/ros/jazzy/setup.bash`) and VENV not activated. A venv is PEP 668-safe:
# nothing is installed into the system Python. KALM_WS overrides the workspace (default: this checkout's ros2_ws).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
WS="${KALM_WS:-$ROOT/ros2_ws}"
FRANKA_ROS2_TAG="${FRANKA_ROS2_TAG:-v3.4.0}"
FRANKA_ROS2_URL="${FRANKA_ROS2_URL:-https://github.com/frankarobotics/franka_ros2.git}"
TORCH_INDEX="https://download.pytorch.org/whl/cpu"

die() { echo "robot_pc: $*" >&2; exit 1; }
need_venv() { [ -n "${1:-}" ] || die "name the virtual environment: scripts/robot_pc.sh $step VENV"; }

make_venv() {
  need_venv "${1:-}"
  python3 -m venv --system-site-packages "$1"
  python3 "$ROOT/scripts/docker_requirements.py" "$ROOT/requirements/lock.txt" > "$1/kalm-requirements.txt"
  "$1/bin/pip" install --no-cache-dir --no-deps --extra-index-url "$TORCH_INDEX" -r "$1/kalm-requirements.txt"
}

install_project() {
  need_venv "${1:-}"
  "$1/bin/pip" install --no-cache-dir --no-deps --no-build-isolation -e "$ROOT"
}

franka_msgs() {
  if [ -n "${AMENT_PREFIX_PATH:-}" ] && ros2 pkg prefix franka_msgs >/dev/null 2>&1; then
    echo "robot_pc: franka_msgs comes from $(ros2 pkg prefix franka_msgs)"
    return
  fi
  [ -d "$WS/src/franka_msgs" ] && { echo "robot_pc: franka_msgs already in $WS/src"; return; }
  local checkout
  checkout="$(mktemp -d)"
  git clone --quiet --depth 1 --branch "$FRANKA_ROS2_TAG" "$FRANKA_ROS2_URL" "$checkout"
  cp -r "$checkout/franka_msgs" "$WS/src/franka_msgs"
  rm -rf "$checkout"
  echo "robot_pc: franka_msgs $FRANKA_ROS2_TAG copied into $WS/src (not tracked: .gitignore)"
}

build() {
  need_venv "${1:-}"
  local venv="$1"
  shift
  [ -z "${VIRTUAL_ENV:-}" ] || die "deactivate the venv first: colcon must be the distribution's"
  (cd "$WS" && colcon build --event-handlers console_cohesion- "$@")
  check_nodes "$venv"
}

check_nodes() {  # every node executable starts under the venv (what `ros2 run` / `ros2 launch` then do)
  set +u  # the activate and colcon scripts read unset variables
  # shellcheck disable=SC1091
  source "$1/bin/activate"
  # shellcheck disable=SC1091
  source "$WS/install/local_setup.bash"
  local bin="$WS/install/kalm_bringup/lib/kalm_bringup" exe
  [ -d "$bin" ] || die "no node executables in $bin: the build did not install kalm_bringup"
  for exe in "$bin"/*; do
    "$exe" --help >/dev/null || die "$(basename "$exe") does not start under $1 (see the error above)"
  done
  echo "robot_pc: every node executable starts under $1"
}

step="${1:-}"
shift || true
case "$step" in
  venv) make_venv "$@" ;;
  project) install_project "$@" ;;
  franka_msgs) franka_msgs ;;
  build) build "$@" ;;
  all) need_venv "${1:-}"; make_venv "$1"; install_project "$1"; franka_msgs; build "$1" ;;
  *) die "usage: scripts/robot_pc.sh {all|venv|project|franka_msgs|build} VENV" ;;
esac
