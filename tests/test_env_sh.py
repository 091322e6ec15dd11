"""scripts/env.sh keeps DDS discovery on this host by default and leaves a user's own choice alone."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _sourced(extra: dict[str, str]) -> dict[str, str]:
    """The environment after `source scripts/env.sh` in a bash that starts from almost nothing."""
    clean = {"HOME": os.environ.get("HOME", "/tmp"), "PATH": "/usr/bin:/bin", **extra}
    result = subprocess.run(["bash", "-c", f"source {ROOT / 'scripts' / 'env.sh'} && env -0"], env=clean,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    return dict(item.split("=", 1) for item in result.stdout.split("\0") if "=" in item)


def test_discovery_is_limited_to_this_host_in_a_clean_environment():
    environment = _sourced({})
    assert environment["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert environment["RMW_IMPLEMENTATION"] == "rmw_fastrtps_cpp"  # the script ran to its end


@pytest.mark.parametrize("preset", ["SUBNET", "OFF"])
def test_a_users_own_discovery_range_survives(preset):
    assert _sourced({"ROS_AUTOMATIC_DISCOVERY_RANGE": preset})["ROS_AUTOMATIC_DISCOVERY_RANGE"] == preset
