"""Print requirements/lock.txt minus what apt's ROS 2 provides (the Docker image uses apt ROS, not pip ROS)."""

from __future__ import annotations

import sys
from pathlib import Path

APT_PROVIDED_PREFIXES = ("ros-", "colcon-", "catkin-pkg", "empy", "lark")


def docker_requirements(lock: Path) -> list[str]:
    lines = [line.strip() for line in lock.read_text().splitlines()]
    pins = [line for line in lines if line and not line.startswith("#")]
    return [pin for pin in pins if not pin.lower().startswith(APT_PROVIDED_PREFIXES)]


if __name__ == "__main__":
    print("\n".join(docker_requirements(Path(sys.argv[1]))))
