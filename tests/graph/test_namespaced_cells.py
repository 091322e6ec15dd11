"""Two sim cells in one ROS domain, each under its own namespace (`/cell_a`, `/cell_b`): every node, topic,
service and action of a cell is under its namespace, the two cells hold the same names there, and nothing
collides. The processes are the real node executables started with the commands `sim_cell.launch.yaml` gives
for `namespace:=cell_a` (its configs included), except that perception loads no skill (it needs a distilled one;
it then answers "no skill loaded") and the policy gets a tiny trained checkpoint."""

from __future__ import annotations

import dataclasses
import json
import subprocess
from pathlib import Path

import pytest

from kalm_cell.launcher.description import package_share, parse_launch_file
from kalm_msgs.srv import DetectKeypoints
from kalm_policy.train import train_policy, write_training_outputs
from tests.kalm_policy.test_train import TINY, demo
from tests.processes import start_process, stop_process, wait_for_graph
from tests.ros_harness import RosHarness, wait_for

pytestmark = pytest.mark.graph
CELLS = ("cell_a", "cell_b")
# ROS 2's own, shared by every node of a domain whatever its namespace
GLOBAL_TOPICS = {"/rosout", "/parameter_events"}
CELL_NODES = {"sim_bridge", "sim_bridge_sensors", "kalm_perception", "kalm_perception_sensors", "kalm_policy",
              "kalm_planner", "kalm_executive", "kalm_executive_sensors"}
CELL_TOPICS = {"/joint_states", "/clock", "/camera/camera/color/image_raw", "/camera/camera/pose",
               "/camera/camera/aligned_depth_to_color/image_raw", "/franka_robot_state_broadcaster/current_pose",
               "/kalm/sim/task_state", "/kalm/perception/markers", "/kalm/executive/markers"}
CELL_SERVICES = {"/kalm/detect_keypoints", "/kalm/sample_trajectories", "/kalm/check_feasibility", "/kalm/sim/reset",
                 "/kalm_planner/set_parameters"}
CELL_ACTIONS = {"/kalm/execute_trajectory", "/kalm/run_skill"}


@pytest.fixture(scope="module")
def policy_skill(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("skill") / "tiny"
    write_training_outputs(train_policy([demo("pull"), demo("press")], dataclasses.replace(TINY, train_steps=5),
                                        progress=False), path / "policy")
    (path / "skill.json").write_text(json.dumps({"format": 1, "name": "tiny"}))
    return path


def cell_commands(namespace: str, skill: Path) -> dict[str, list[str]]:
    """sim_cell.launch.yaml's processes for `namespace`, perception without a skill."""
    launch = package_share("kalm_bringup") / "launch" / "sim_cell.launch.yaml"
    specs = parse_launch_file(launch, {"namespace": namespace, "skill_dir": str(skill), "camera_rate": "2.0"})
    commands = {spec.name: spec.cmd for spec in specs}
    perception = commands["kalm_perception"]
    at = perception.index(f"skill_dir:={skill}")
    commands["kalm_perception"] = perception[:at - 1] + perception[at + 1:]  # drop "-p skill_dir:=..."
    return commands


@pytest.fixture(scope="module")
def cells(policy_skill, graph_domain):
    processes: dict[str, subprocess.Popen] = {}
    for cell in CELLS:
        for name, cmd in cell_commands(cell, policy_skill).items():
            processes[f"{cell}/{name}"] = start_process(cmd, graph_domain)
    try:
        wait_for_graph(graph_domain, processes, timeout=240.0, services=[
            f"/{cell}{name}" for cell in CELLS for name in
            (*CELL_SERVICES, *(f"{action}/_action/send_goal" for action in CELL_ACTIONS))])
        probe = RosHarness("namespace_probe", domain_id=graph_domain)
        try:
            yield probe
        finally:
            probe.close()
    finally:
        for name, process in processes.items():
            output = stop_process(process)
            assert process.returncode in (0, -9), f"{name} exited {process.returncode}:\n{output}"


def split(names: set[str], what: str) -> dict[str, set[str]]:
    """The names under each cell's namespace, that prefix taken off; fails on a name under neither."""
    per_cell: dict[str, set[str]] = {cell: set() for cell in CELLS}
    for name in names:
        cell = name.split("/")[1]
        assert cell in per_cell, f"{what} {name} is outside both cells' namespaces"
        per_cell[cell].add(name.removeprefix(f"/{cell}"))
    return per_cell


def test_every_node_is_in_its_cells_namespace(cells):
    def nodes() -> set[str]:
        return {f"{ns.rstrip('/')}/{name}" for name, ns in cells.node.get_node_names_and_namespaces()
                if name not in ("namespace_probe", "graph_probe")}

    assert wait_for(lambda: len(nodes()) >= 2 * len(CELL_NODES), 30), f"not every node discovered: {nodes()}"
    per_cell = split(nodes(), "node")
    assert per_cell["cell_a"] == per_cell["cell_b"] == {f"/{name}" for name in CELL_NODES}


def test_every_topic_service_and_action_is_in_its_cells_namespace(cells):
    from rclpy.action import get_action_names_and_types

    node = cells.node

    def graph() -> tuple[set[str], set[str], set[str]]:
        topics = {name for name, _ in node.get_topic_names_and_types()} - GLOBAL_TOPICS
        services = {name for name, _ in node.get_service_names_and_types()
                    if not name.startswith("/namespace_probe/")}
        actions = {name for name, _ in get_action_names_and_types(node)}
        return topics, services, actions

    def complete() -> bool:
        topics, services, actions = graph()
        return all(f"/{cell}{name}" in found for cell in CELLS
                   for names, found in ((CELL_TOPICS, topics), (CELL_SERVICES, services), (CELL_ACTIONS, actions))
                   for name in names)

    assert wait_for(complete, 30), f"not every cell name is on the graph: {graph()}"
    for what, names in zip(("topic", "service", "action"), graph(), strict=True):
        per_cell = split(names, what)  # each name under one cell's namespace: none shared, none colliding
        assert per_cell["cell_a"] == per_cell["cell_b"], what  # the same cell twice


def test_each_cell_answers_under_its_own_namespace(cells, graph_domain, monkeypatch):
    from kalm_cell.cell_client import CellClient

    for cell in CELLS:
        answer = cells.call(DetectKeypoints, f"/{cell}/kalm/detect_keypoints", DetectKeypoints.Request())
        assert not answer.success and "no skill loaded" in answer.message
    monkeypatch.setenv("ROS_DOMAIN_ID", str(graph_domain))
    with CellClient("namespaced_cli", namespace="cell_b") as client:  # `kalm run --namespace cell_b`
        assert client.name("kalm/run_skill") == "/cell_b/kalm/run_skill"
        client.wait_for_graph(timeout=30.0)
