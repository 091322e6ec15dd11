"""The launch files put every node of a cell in the cell's namespace (`namespace:=cell_a`), and by default in none:
with relative graph names that moves every name of the cell. The configs' keys match a node in any namespace."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from kalm_cell.launcher.description import parse_launch_file

BRINGUP = Path(__file__).resolve().parents[2] / "ros2_ws" / "src" / "kalm_bringup"
LAUNCHES = {"sim_cell.launch.yaml": {"skill_dir": "skills/x"}, "robot_cell.launch.yaml": {"skill_dir": "skills/x"},
            "distill.launch.yaml": {}}


def _namespaces(launch: str, **arguments: str) -> dict[str, str]:
    specs = parse_launch_file(BRINGUP / "launch" / launch, LAUNCHES[launch] | arguments)
    return {spec.name: next(a.split(":=", 1)[1] for a in spec.cmd if a.startswith("__ns:=")) for spec in specs}


@pytest.mark.parametrize("launch", sorted(LAUNCHES))
def test_every_node_of_a_launch_is_in_the_cells_namespace(launch):
    assert set(_namespaces(launch, namespace="cell_a").values()) == {"/cell_a"}
    assert set(_namespaces(launch).values()) == {"/"}


def test_the_cell_nodes_names_and_no_graph_name_in_a_config_is_absolute():
    names = set(_namespaces("sim_cell.launch.yaml")) | set(_namespaces("robot_cell.launch.yaml"))
    assert names == {"sim_bridge", "franka_bridge", "kalm_perception", "kalm_policy", "kalm_planner", "kalm_executive"}
    for config in sorted((BRINGUP / "config").glob("*.yaml")):
        for key, section in yaml.safe_load(config.read_text()).items():
            assert key.startswith("/**/"), f"{config.name}: {key} matches the node in one namespace only"
            for name, value in section["ros__parameters"].items():
                assert not (isinstance(value, str) and value.startswith("/")), f"{config.name}: {name}: {value}"


@pytest.mark.parametrize("config", sorted(p.name for p in (BRINGUP / "config").glob("*.yaml")))
def test_a_config_reaches_its_node_in_a_namespace(ros, config):
    import rclpy

    path = BRINGUP / "config" / config
    for key, section in yaml.safe_load(path.read_text()).items():
        node = rclpy.create_node(key.removeprefix("/**/"), namespace="cell_a", context=ros.context,
                                 cli_args=["--ros-args", "--params-file", str(path)],
                                 automatically_declare_parameters_from_overrides=True)
        try:
            missing = [name for name in section["ros__parameters"] if not node.has_parameter(name)]
            assert not missing, f"{config}: {key} does not reach /cell_a/{node.get_name()}: {missing}"
        finally:
            node.destroy_node()
