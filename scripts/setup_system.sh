#!/usr/bin/env bash
# Install the system libraries the Python wheels need (Debian/Ubuntu), only when missing. Idempotent.
set -euo pipefail
# shared library -> Debian package that provides it
declare -A LIBS=(
  [libusb-1.0.so.0]=libusb-1.0-0      # open3d
  [libOSMesa.so.8]=libosmesa6         # MuJoCo offscreen rendering without a GPU
  [libEGL.so.1]=libegl1
  [libGL.so.1]=libgl1
  [libgomp.so.1]=libgomp1             # open3d / torch OpenMP
)
missing=()
for lib in "${!LIBS[@]}"; do
  ldconfig -p | grep -q "$lib" || missing+=("${LIBS[$lib]}")
done
command -v cmake >/dev/null || missing+=(cmake)
command -v g++ >/dev/null || missing+=(g++)
# tests/test_robot_pc.py builds kalm_bringup with the system interpreter, as apt's colcon does on a robot PC
/usr/bin/python3 -c "import setuptools" 2>/dev/null || missing+=(python3 python3-setuptools)
[ ${#missing[@]} -eq 0 ] && exit 0
echo "setup: installing system packages: ${missing[*]}"
SUDO=""
if [ "$(id -u)" -ne 0 ]; then
  command -v sudo >/dev/null || { echo "setup: need root (or sudo) to apt-get install ${missing[*]}" >&2; exit 1; }
  SUDO=sudo
fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
