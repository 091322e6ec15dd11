"""The robot-PC image can only be built where Docker runs; here we check what it depends on."""

from __future__ import annotations

import re
from pathlib import Path

from scripts.docker_requirements import docker_requirements

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = (ROOT / "Dockerfile").read_text()


def test_every_copied_path_exists():
    sources = [line.split()[1:-1] for line in DOCKERFILE.splitlines() if line.startswith("COPY ")]
    assert sources
    for paths in sources:
        for path in paths:
            assert (ROOT / path).exists(), f"Dockerfile copies {path}, which is not in the repo"


def test_installs_from_the_same_lock_as_make_setup():
    robot_pc = (ROOT / "scripts" / "robot_pc.sh").read_text()  # the image's install steps (tests/test_robot_pc.py)
    assert "COPY requirements/lock.txt requirements/lock.txt" in DOCKERFILE
    assert "requirements/lock.txt" in robot_pc and "scripts/docker_requirements.py" in robot_pc
    assert "requirements/lock.txt" in (ROOT / "scripts" / "setup_venv.sh").read_text()
    assert re.search(r"pip\" install .*--no-deps", robot_pc)


def test_docker_requirements_drop_only_what_apt_ros_provides():
    lock = ROOT / "requirements" / "lock.txt"
    pins = [p for p in lock.read_text().splitlines() if p and not p.startswith("#")]
    kept = docker_requirements(lock)
    dropped = set(pins) - set(kept)
    assert dropped and all(p.startswith(("ros-", "colcon-", "catkin-pkg", "empy", "lark")) for p in dropped)
    assert any(p.startswith("torch==2.13.0") for p in kept)
    assert not any(p.startswith("torchvision") for p in pins)


def test_copies_every_packaged_python_package():
    from tests.test_layering import packaged_tops

    copied = {line.split()[1] for line in DOCKERFILE.splitlines() if line.startswith("COPY ")}
    missing = [top for top in packaged_tops() if top not in copied]
    assert not missing, f"pyproject.toml packages {missing}, which the Dockerfile does not copy"


def test_the_image_discovers_as_env_sh_does():
    entrypoint = (ROOT / "scripts" / "docker_entrypoint.sh").read_text()
    env_sh = (ROOT / "scripts" / "env.sh").read_text()
    for variable in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE"):
        assert variable in env_sh and variable in entrypoint, variable
    assert "COPY scripts/fastdds.xml" in DOCKERFILE
