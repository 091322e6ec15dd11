"""Adding a robot bridge (docs/architecture.md): a module on the shared base, a launch file and a config are all
it takes for the cell's ExecuteTrajectory action to be served, and the base names every failure."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from kalm_msgs.action import ExecuteTrajectory
from kalm_msgs_py.trajectory import data_to_joint_trajectory, make_trajectory
from tests.ros_harness import wait_for

pytestmark = pytest.mark.graph

LAUNCH = """
launch:
- arg: {{name: label, default: "from-the-launch-file"}}
- executable:
    cmd: "{python} -m tests.kalm_cell.throwaway_bridge --ros-args --params-file {config} -p label:=$(var label)"
    name: throwaway_bridge
"""
CONFIG = """
/**:
  ros__parameters:
    label: "from-the-config"
"""


@pytest.fixture(scope="module")
def launched(tmp_path_factory, ros_module, graph_domain):
    folder = tmp_path_factory.mktemp("bridge")
    (folder / "throwaway_bridge.yaml").write_text(CONFIG)
    launch_file = folder / "throwaway_cell.launch.yaml"
    launch_file.write_text(LAUNCH.format(python=sys.executable, config=folder / "throwaway_bridge.yaml"))
    environment = {**os.environ, "ROS_DOMAIN_ID": str(graph_domain)}
    process = subprocess.Popen([sys.executable, "-m", "kalm_cell.cli", "launch", str(launch_file), "label:=cli"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=environment)
    client = ros_module.action_client(ExecuteTrajectory, "/kalm/execute_trajectory", heartbeat=True)
    try:
        assert client.wait_for_server(timeout_sec=60), "the launched bridge never served /kalm/execute_trajectory"
        yield client
    finally:
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=20)
        assert process.returncode == 0, output


def execute(client, gripper=(), during=None) -> ExecuteTrajectory.Result:
    trajectory = make_trajectory(["a", "b"], np.array([[0.0, 0.0], [0.1, 0.2]]), np.array([0.0, 1.0]))
    goal = ExecuteTrajectory.Goal(trajectory=data_to_joint_trajectory(trajectory), gripper=list(gripper))
    handle = client.send_goal_and_wait(goal, 30)
    assert handle is not None, "the bridge rejected the goal"
    future = handle.get_result_async()
    if during is not None:
        during(handle)
    assert wait_for(future.done, timeout=30)
    return future.result().result


def test_a_launched_bridge_serves_trajectories_with_its_parameters(launched):
    result = execute(launched)
    assert result.success and result.message == "executed by cli"  # the launch argument beats the config
    assert result.points_executed == 2
    assert list(result.final_state.position) == pytest.approx([0.1, 0.2])


def test_an_exception_in_the_bridge_aborts_naming_it(launched):
    result = execute(launched, gripper=[-1.0, -1.0])
    assert not result.success
    assert result.message == "bridge error: RuntimeError: fault injected by the test"


def test_a_failure_without_a_reason_still_gets_one(launched):
    result = execute(launched, gripper=[-2.0, -2.0])
    assert not result.success and result.message  # never an empty abort message
    assert "no reason" in result.message


def test_the_base_stops_a_goal_whose_client_stops_proving_it_is_alive(launched):
    def go_silent(handle) -> None:
        time.sleep(0.5)  # under way
        launched.end_heartbeat(handle.goal_id)

    started = time.monotonic()
    result = execute(launched, gripper=[-3.0, -3.0], during=go_silent)
    assert not result.success
    assert result.message == "client stopped proving it is alive: no heartbeat for 0.3 s: stopped"
    assert time.monotonic() - started < 10.0  # not the 30 s the goal asked for


def test_the_base_stops_a_cancelled_goal(launched):
    def cancel(handle) -> None:
        time.sleep(0.5)
        handle.cancel_goal_async()

    result = execute(launched, gripper=[-3.0, -3.0], during=cancel)
    assert not result.success and result.message == "cancelled on request: stopped"
