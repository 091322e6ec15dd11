"""The arm controller kalm_bringup ships for franka_ros2's franka.launch.py is the one the Franka bridge commands."""

from __future__ import annotations

from pathlib import Path

import yaml

from kalm_planner.description import FR3_JOINT_NAMES

ROOT = Path(__file__).resolve().parents[2]
SOURCE = ROOT / "ros2_ws" / "src" / "kalm_bringup" / "config"
INSTALLED = ROOT / "ros2_ws" / "install" / "kalm_bringup" / "share" / "kalm_bringup" / "config"
CONTROLLER = Path("franka_ros2") / "fr3_arm_controller.yaml"


def test_the_controller_is_the_bridges_and_moves_the_fr3_joints_ending_at_rest():
    bridge = yaml.safe_load((SOURCE / "franka_bridge.yaml").read_text())["/**/franka_bridge"]["ros__parameters"]
    (key, section), = yaml.safe_load((SOURCE / CONTROLLER).read_text()).items()
    assert key == "/**/" + bridge["arm_controller_action"].split("/")[0]
    parameters = section["ros__parameters"]
    assert parameters["joints"] == list(FR3_JOINT_NAMES)
    assert parameters["allow_nonzero_velocity_at_trajectory_end"] is False
    assert set(parameters["gains"]) == set(FR3_JOINT_NAMES)


def test_the_build_installs_it_where_the_docs_point():
    assert (INSTALLED / CONTROLLER).read_text() == (SOURCE / CONTROLLER).read_text()
    assert f"share/kalm_bringup/config/{CONTROLLER}" in (ROOT / "docs" / "robot.md").read_text()
