"""kalm_bringup's package.xml declares what the nodes need, so rosdep on a robot PC installs it (issue: it declared
neither control_msgs, franka_msgs, trajectory_msgs nor action_msgs, nor any Python dependency)."""

from __future__ import annotations

import xml.etree.ElementTree as ElementTree
from pathlib import Path

from ament_index_python.packages import get_packages_with_prefixes

from tests.test_layering import imported_modules, module_name, packaged_tops

ROOT = Path(__file__).resolve().parents[2]
BRINGUP = ROOT / "ros2_ws" / "src" / "kalm_bringup" / "package.xml"
KALM_MSGS = ROOT / "ros2_ws" / "src" / "kalm_msgs" / "package.xml"
# pip name (requirements/base.in) -> its rosdep key, where rosdep has one
ROSDEP_KEYS = {"numpy": "python3-numpy", "scipy": "python3-scipy", "matplotlib": "python3-matplotlib",
               "pyyaml": "python3-yaml", "tqdm": "python3-tqdm", "packaging": "python3-packaging"}


def declared(package_xml: Path, *tags: str) -> set[str]:
    root = ElementTree.parse(package_xml).getroot()
    return {element.text.strip() for tag in tags for element in root.iter(tag)}


def imported_tops() -> dict[str, str]:
    """Top-level module -> the first of our modules importing it, over every packaged module (lazy imports too)."""
    found: dict[str, str] = {}
    for top in packaged_tops():
        for path in sorted((ROOT / top).rglob("*.py")):
            module = module_name(path)
            for _, target in imported_modules(path.read_text(), module):
                found.setdefault(target.split(".")[0], module)
    return found


def runtime_pip_requirements() -> list[str]:
    """requirements/base.in minus the ROS wheels, the interface build tools and the dev section."""
    names = []
    for line in (ROOT / "requirements" / "base.in").read_text().split("# dev")[0].splitlines():
        name = line.split("#")[0].strip().split("==")[0]
        if name and not name.startswith(("ros-", "colcon-")):
            names.append(name)
    return names


def test_every_ros_package_the_nodes_import_is_an_exec_depend():
    ros_packages = set(get_packages_with_prefixes())
    needed = {top: module for top, module in imported_tops().items() if top in ros_packages}
    assert {"rclpy", "control_msgs", "franka_msgs", "trajectory_msgs", "kalm_msgs"} <= set(needed)
    missing = {top: module for top, module in needed.items() if top not in declared(BRINGUP, "exec_depend")}
    assert not missing, f"{BRINGUP}: no <exec_depend> for {missing} (package: first module importing it)"


def test_python_dependencies_have_their_rosdep_key_or_a_pip_line_in_the_robot_docs():
    keys = declared(BRINGUP, "exec_depend")
    robot_docs = (ROOT / "docs" / "robot.md").read_text()
    for name in runtime_pip_requirements():
        if name in ROSDEP_KEYS:
            assert ROSDEP_KEYS[name] in keys, f"{BRINGUP}: no <exec_depend>{ROSDEP_KEYS[name]}</exec_depend>"
        else:
            assert f"`{name}`" in robot_docs, f"docs/robot.md does not list {name} (no rosdep key) with its pip line"


def test_the_interfaces_declare_action_msgs_for_their_actions():
    assert any((ROOT / "ros2_ws" / "src" / "kalm_msgs" / "action").glob("*.action"))
    assert "action_msgs" in declared(KALM_MSGS, "depend", "exec_depend")
