# Source me (bash): `source scripts/env.sh`. Activates the venv and puts the built interfaces on the paths.
# Created by `make setup`; safe to source more than once.
KALM_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export KALM_ROOT
if [ ! -x "$KALM_ROOT/.venv/bin/python" ]; then
  echo "kalm: no virtual environment at $KALM_ROOT/.venv: run 'make setup' first" >&2
  return 1 2>/dev/null || exit 1
fi
# shellcheck disable=SC1091
source "$KALM_ROOT/.venv/bin/activate"
_kalm_prepend() {  # _kalm_prepend VAR DIR: put DIR first in VAR once
  local current="${!1:-}"
  case ":$current:" in *":$2:"*) ;; *) export "$1"="$2${current:+:$current}" ;; esac
}
_kalm_prepend AMENT_PREFIX_PATH "$VIRTUAL_ENV"
# ros2_ws, plus any install folders named in KALM_EXTRA_WORKSPACES (colon-separated; the tests add theirs).
_kalm_installs="$KALM_ROOT/ros2_ws/install${KALM_EXTRA_WORKSPACES:+:$KALM_EXTRA_WORKSPACES}"
for _pkg_prefix in $(for _ws in ${_kalm_installs//:/ }; do echo "$_ws"/*/; done); do
  [ -d "$_pkg_prefix" ] || continue
  _pkg_prefix="${_pkg_prefix%/}"
  [ -f "$_pkg_prefix/share/colcon-core/packages/$(basename "$_pkg_prefix")" ] || continue
  _kalm_prepend AMENT_PREFIX_PATH "$_pkg_prefix"
  [ -d "$_pkg_prefix/lib/python3.11/site-packages" ] && _kalm_prepend PYTHONPATH "$_pkg_prefix/lib/python3.11/site-packages"
  [ -d "$_pkg_prefix/lib" ] && _kalm_prepend LD_LIBRARY_PATH "$_pkg_prefix/lib"
done
unset _pkg_prefix _ws _kalm_installs
unset -f _kalm_prepend
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
# DDS discovery stays on this host unless the user opens it (docs/robot.md: a multi-host cell sets SUBNET or
# ROS_STATIC_PEERS): a demo must not meet, or command, another cell on the same network.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export FASTRTPS_DEFAULT_PROFILES_FILE="${FASTRTPS_DEFAULT_PROFILES_FILE:-$KALM_ROOT/scripts/fastdds.xml}"  # 5 s lease
# The 2 CI cores are shared: torch code reads this (kalm_runtime.compute.configure_torch).
export KALM_TORCH_THREADS="${KALM_TORCH_THREADS:-1}"
# Idle OpenMP threads sleep instead of spinning: spinning threads on shared cores made 2-thread torch 4-10x slower
# (benchmarks/thread_ab.py, docs/benchmarks.md "Compute under load").
export OMP_WAIT_POLICY="${OMP_WAIT_POLICY:-PASSIVE}"
export MUJOCO_GL="${MUJOCO_GL:-osmesa}"
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-osmesa}"
