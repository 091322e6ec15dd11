#!/usr/bin/env bash
# Container entrypoint: apt ROS 2 Jazzy + the KALM workspace + the project venv, then the given command.
set -e
# shellcheck disable=SC1091
source /opt/ros/jazzy/setup.bash
# shellcheck disable=SC1091
source /kalm/ros2_ws/install/local_setup.bash
# shellcheck disable=SC1091
source /kalm/.venv/bin/activate
export KALM_TORCH_THREADS="${KALM_TORCH_THREADS:-2}"
# As scripts/env.sh: discovery on this host unless opened (docs/robot.md), a 5 s DDS participant lease.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export FASTRTPS_DEFAULT_PROFILES_FILE="${FASTRTPS_DEFAULT_PROFILES_FILE:-/kalm/fastdds.xml}"
exec "$@"
