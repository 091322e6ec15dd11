#!/usr/bin/env bash
# Container entrypoint: apt ROS 2 Jazzy + the KALM workspace + the project venv, then the given command; a launch
# file name starts that launch file of kalm_bringup:
#   docker run ... kalm-cell robot_cell.launch.yaml skill_dir:=/kalm/skills/drawer-open
#   docker run ... kalm-cell ros2 topic list
# KALM_HOME and KALM_ROS_SETUP are the image's paths (scripts/robot_pc.sh installed there); tests/test_robot_pc.py
# runs this script against the layout it builds.
set -e
KALM_HOME="${KALM_HOME:-/kalm}"
set +u
# shellcheck disable=SC1090
source "${KALM_ROS_SETUP:-/opt/ros/jazzy/setup.bash}"
# shellcheck disable=SC1091
source "$KALM_HOME/ros2_ws/install/local_setup.bash"
# shellcheck disable=SC1091
source "$KALM_HOME/.venv/bin/activate"
export KALM_TORCH_THREADS="${KALM_TORCH_THREADS:-1}"
# Idle OpenMP threads sleep instead of spinning: spinning threads on shared cores made 2-thread torch 4-10x slower
# (benchmarks/thread_ab.py, docs/benchmarks.md "Compute under load").
export OMP_WAIT_POLICY="${OMP_WAIT_POLICY:-PASSIVE}"
# As scripts/env.sh: discovery on this host unless opened (docs/robot.md), a 5 s DDS participant lease.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export FASTRTPS_DEFAULT_PROFILES_FILE="${FASTRTPS_DEFAULT_PROFILES_FILE:-$KALM_HOME/fastdds.xml}"
case "${1:-}" in
  *.launch.yaml | *.launch.xml | *.launch.py) set -- ros2 launch kalm_bringup "$@" ;;
esac
exec "$@"
