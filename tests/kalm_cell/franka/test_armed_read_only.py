"""`armed` is a start-up-only parameter: `ros2 param set` on it is refused and the bridge stays as it started;
every shipped default keeps the real arm in dry run."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import DescribeParameters, GetParameters, SetParameters

from kalm_cell.launcher.description import parse_launch_file
from kalm_planner.description import FR3_JOINT_NAMES, READY_POSE
from tests.processes import node_command, read_records, start_process, stop_process, wait_for_graph

BRINGUP = Path(__file__).resolve().parents[3] / "ros2_ws" / "src" / "kalm_bringup"


def test_robot_cell_launch_and_config_default_to_dry_run():
    launch = yaml.safe_load((BRINGUP / "launch" / "robot_cell.launch.yaml").read_text())["launch"]
    [armed_arg] = [a["arg"] for a in launch if "arg" in a and a["arg"]["name"] == "armed"]
    assert armed_arg["default"] == "false"
    config = yaml.safe_load((BRINGUP / "config" / "franka_bridge.yaml").read_text())
    assert config["/**/franka_bridge"]["ros__parameters"]["armed"] is False
    assert config["/**/franka_bridge"]["ros__parameters"]["gripper_prefix"] == "franka_gripper"  # franka_ros2 Jazzy


def test_robot_cell_launch_gives_the_bridge_armed_false_unless_asked():
    """The bridge's command as `kalm launch` resolves the launch file (its config from the installed share)."""
    def bridge_command(**arguments: str) -> list[str]:
        specs = parse_launch_file(BRINGUP / "launch" / "robot_cell.launch.yaml", {"skill_dir": "x", **arguments})
        [bridge] = [s for s in specs if s.name == "franka_bridge"]
        return bridge.cmd

    assert "armed:=false" in bridge_command()
    assert "armed:=true" in bridge_command(armed="true")


@pytest.fixture(scope="module")
def dry_bridge(tmp_path_factory, graph_domain):
    """The fake franka_ros2 and a Franka bridge started as robot_cell.launch.yaml names it, without `armed`."""
    pytest.importorskip("control_msgs.action", reason="run via scripts/run_tests.sh (builds the test-only "
                        "control_msgs / franka_msgs workspace)")
    record = tmp_path_factory.mktemp("fake") / "record.jsonl"
    record.touch()
    fake = start_process([sys.executable, "-m", "tests.kalm_cell.franka.fake_franka", record], graph_domain)
    bridge = start_process(node_command("kalm_franka_bridge", "-r", "__node:=franka_bridge"), graph_domain)
    processes = {"fake": fake, "bridge": bridge}
    wait_for_graph(graph_domain, processes, ["/franka_bridge/set_parameters", "/kalm/execute_trajectory/_action/"
                                             "send_goal", "/fr3_arm_controller/follow_joint_trajectory/_action/"
                                             "send_goal"])
    yield record
    outputs = {name: stop_process(p) for name, p in processes.items()}
    for name, process in processes.items():
        assert process.returncode == 0, f"{name} exited {process.returncode}:\n{outputs[name]}"


def _armed(ros) -> bool:
    response = ros.call(GetParameters, "/franka_bridge/get_parameters", GetParameters.Request(names=["armed"]))
    [value] = response.values
    assert value.type == ParameterType.PARAMETER_BOOL
    return value.bool_value


@pytest.mark.graph
def test_setting_armed_from_another_process_is_refused_and_the_bridge_stays_in_dry_run(dry_bridge, ros_module):
    from kalm_msgs.action import ExecuteTrajectory
    from kalm_msgs_py.trajectory import data_to_joint_trajectory, make_trajectory
    from tests.ros_harness import wait_for

    ros = ros_module
    descriptors = ros.call(DescribeParameters, "/franka_bridge/describe_parameters",
                           DescribeParameters.Request(names=["armed", "error_recovery"])).descriptors
    assert [(d.name, d.read_only) for d in descriptors] == [("armed", True), ("error_recovery", True)]
    assert _armed(ros) is False
    arm = Parameter(name="armed", value=ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=True))
    [result] = ros.call(SetParameters, "/franka_bridge/set_parameters",
                        SetParameters.Request(parameters=[arm])).results
    assert not result.successful and "read-only" in result.reason and "armed" in result.reason
    assert _armed(ros) is False

    client = ros.action_client(ExecuteTrajectory, "/kalm/execute_trajectory", heartbeat=True)
    assert client.wait_for_server(timeout_sec=30)
    shape = 0.5 - 0.5 * np.cos(np.linspace(0, np.pi, 11))
    trajectory = make_trajectory(FR3_JOINT_NAMES, READY_POSE + np.outer(shape, np.full(7, 0.1)),
                                 np.linspace(0.0, 1.0, 11))
    handle = client.send_goal_and_wait(ExecuteTrajectory.Goal(trajectory=data_to_joint_trajectory(trajectory)), 30)
    assert handle is not None and handle.accepted
    result_future = handle.get_result_async()
    assert wait_for(result_future.done, 60)
    outcome = result_future.result().result
    assert outcome.success and outcome.message.startswith("dry run"), outcome.message
    assert read_records(dry_bridge) == []  # nothing reached the controller or the gripper
