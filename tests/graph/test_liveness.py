"""No motion outlives its commander: both bridges stop a running trajectory when its client is SIGKILLed (the lease
of kalm_cell.bridge_common: the client's heartbeats stop), when the client stops proving it is alive, and when the
bridge itself is stopped (SIGINT / SIGTERM); a goal whose client sends no heartbeat never moves. Every node is its
own process. The bounds are generous (loaded CI cores); `python -m benchmarks.stop_latency` measures the figures
(target 0.5 s)."""

from __future__ import annotations

import signal
import sys
import time

import numpy as np
import pytest

from benchmarks.stop_latency import (
    FRANKA_BRIDGE,
    MOVING,
    SIM_BRIDGE,
    Observer,
    fake_franka,
    franka_bridge_signal,
    franka_stop,
    records,
    sim_client_kill,
)
from kalm_msgs.action import ExecuteTrajectory
from kalm_msgs_py.trajectory import data_to_joint_trajectory, make_trajectory
from kalm_planner.description import FR3_JOINT_NAMES
from kalm_runtime.action_client import ActionClient
from tests.processes import node_command, start_process, stop_process, wait_for_graph
from tests.ros_harness import RosHarness, quiet_domain, wait_for

pytestmark = pytest.mark.graph
STOPPED_WITHIN = 2.0  # s: the 0.3 s default lease, plus a wide margin for loaded cores (benchmarks.stop_latency)
# s from a signal to the bridge until its controller goal's cancel arrives: the process's own shutdown (0.016 s
# median on idle cores, benchmarks.stop_latency; 2.4 s once with a second test worker's sim cells beside it); the
# 6 s motion still has over 5 s to run, so a cancel by then is the shutdown's, not the motion's end
SHUTDOWN_CANCELLED_WITHIN = 4.0
SEND_GOAL = "/kalm/execute_trajectory/_action/send_goal"


@pytest.fixture(scope="module")
def sim(graph_domain):
    bridge = start_process(SIM_BRIDGE, graph_domain)
    wait_for_graph(graph_domain, {"sim_bridge": bridge}, [SEND_GOAL])
    observer = Observer(graph_domain)
    yield observer
    observer.close()
    output = stop_process(bridge)
    assert bridge.returncode == 0, output


def _slow_goal(start: np.ndarray, delta: float = 0.4, duration: float = 6.0, gripper=()) -> ExecuteTrajectory.Goal:
    shape = 0.5 - 0.5 * np.cos(np.linspace(0, np.pi, 41))
    offsets = np.zeros(7)
    offsets[0] = delta
    trajectory = make_trajectory(FR3_JOINT_NAMES, start + np.outer(shape, offsets), np.linspace(0, duration, 41))
    return ExecuteTrajectory.Goal(trajectory=data_to_joint_trajectory(trajectory), gripper=list(gripper))


def _result(handle, timeout: float = 30.0):
    future = handle.get_result_async()
    assert wait_for(future.done, timeout), "no result"
    return future.result()


def test_sim_arm_rests_soon_after_its_client_is_killed(sim, graph_domain):
    assert sim_client_kill(sim, graph_domain, 1.0) < STOPPED_WITHIN


def test_a_client_that_stops_its_heartbeat_gets_an_abort_naming_it(sim, ros_module):
    client = ros_module.action_client(ExecuteTrajectory, "/kalm/execute_trajectory", heartbeat=True)
    assert client.wait_for_server(timeout_sec=30)
    handle = client.send_goal_and_wait(_slow_goal(sim.latest()[1], delta=-0.4), 30)
    assert handle is not None
    result = handle.get_result_async()
    moving = wait_for(lambda: np.abs(sim.latest()[2]).max() > MOVING or result.done(), 15)
    assert moving and not result.done(), f"the arm never got under way: {result.done() and result.result()}"
    stopped = time.monotonic()
    client.end_heartbeat(handle.goal_id)
    outcome = _result(handle)
    assert outcome.status == 6  # GoalStatus.ABORTED
    assert outcome.result.message == ("client stopped proving it is alive: no heartbeat for 0.3 s: the arm was "
                                      "brought to rest")
    assert sim.at_rest_since(stopped) < STOPPED_WITHIN


def test_a_goal_without_heartbeats_never_moves(sim, graph_domain):
    harness = RosHarness("no_heartbeat_client", graph_domain)
    try:
        client = ActionClient(harness.node, ExecuteTrajectory, "/kalm/execute_trajectory")  # no heartbeat
        assert client.wait_for_server(timeout_sec=30)
        before = sim.latest()[1]
        handle = client.send_goal_and_wait(_slow_goal(before), 30)
        assert handle is not None
        outcome = _result(handle)
        assert outcome.status == 6 and "no heartbeat from the goal's client" in outcome.result.message
        assert "nothing moved" in outcome.result.message
        assert np.abs(sim.latest()[1] - before).max() < 1e-3
    finally:
        harness.close()


class Franka:
    """The fake franka_ros2 in a domain of its own (the sim bridge of this module publishes the same topics)."""

    def __init__(self, record, domain: int, ros: RosHarness) -> None:
        self.record, self.domain, self.ros = record, domain, ros


@pytest.fixture(scope="module")
def franka(tmp_path_factory, graph_domain):
    """The fake franka_ros2 alone; each test starts the bridge it needs."""
    domain = quiet_domain(graph_domain + 7)
    record = tmp_path_factory.mktemp("fake") / "record.jsonl"
    record.touch()
    fake = start_process(fake_franka(record), domain)
    wait_for_graph(domain, {"fake": fake}, ["/fr3_arm_controller/follow_joint_trajectory/_action/send_goal"])
    ros = RosHarness("liveness_franka_client", domain)
    yield Franka(record, domain, ros)
    ros.close()
    output = stop_process(fake)
    assert fake.returncode == 0, output


@pytest.fixture
def franka_bridge(franka):
    bridge = start_process(FRANKA_BRIDGE, franka.domain)
    wait_for_graph(franka.domain, {"bridge": bridge}, [SEND_GOAL])
    yield bridge
    output = stop_process(bridge)
    assert bridge.returncode == 0, output


def test_franka_controller_goal_is_cancelled_soon_after_the_client_is_killed(franka, franka_bridge):
    assert franka_stop(franka.record, franka.domain, 1.0) < STOPPED_WITHIN


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_franka_bridge_stopped_mid_motion_cancels_its_controller_goal(franka, sig):
    direction = 1.0 if sig == signal.SIGINT else -1.0
    assert franka_bridge_signal(franka.record, franka.domain, sig, direction) < SHUTDOWN_CANCELLED_WITHIN  # exits 0


def test_franka_gripper_goal_is_cancelled_when_the_lease_is_lost(franka, franka_bridge):
    from std_srvs.srv import SetBool

    ros, record = franka.ros, franka.record
    ros.call(SetBool, "/fake_franka/slow_gripper", SetBool.Request(data=True))
    try:
        client = ros.action_client(ExecuteTrajectory, "/kalm/execute_trajectory", heartbeat=True)
        assert client.wait_for_server(timeout_sec=30)
        before = len(records(record))
        start, gripper_open = _fake_arm(ros)
        gripper = [0.0 if gripper_open else 1.0] * 41  # the other way: a gripper step comes first
        handle = client.send_goal_and_wait(_slow_goal(start, delta=0.1, duration=1.0, gripper=gripper), 30)
        assert handle is not None
        assert wait_for(lambda: any(r["kind"] in ("move", "grasp") for r in records(record)[before:]), 10)
        client.end_heartbeat(handle.goal_id)
        outcome = _result(handle)
    finally:
        ros.call(SetBool, "/fake_franka/slow_gripper", SetBool.Request(data=False))
    assert outcome.status == 6 and outcome.result.message.startswith("client stopped proving it is alive")
    assert "cancelled the gripper" in outcome.result.message
    sent = records(record)[before:]
    assert [r["kind"] for r in sent][-1] == "cancel" and sent[-1]["action"] in ("move", "grasp")
    assert "trajectory" not in [r["kind"] for r in sent]  # stopped before the arm segment


def _fake_arm(ros) -> tuple[np.ndarray, bool]:
    """The fake arm's joint positions and whether its gripper is open, from its latest /joint_states."""
    from sensor_msgs.msg import JointState

    if "liveness_states" not in ros.__dict__:
        ros.liveness_states = []
        ros.node.create_subscription(JointState, "/joint_states", ros.liveness_states.append, 10)
    assert wait_for(lambda: ros.liveness_states, 30), "no /joint_states"
    latest = ros.liveness_states[-1]
    index = {n: i for i, n in enumerate(latest.name)}
    width = 2.0 * latest.position[index["fr3_finger_joint1"]]
    return np.array([latest.position[index[n]] for n in FR3_JOINT_NAMES]), width > 0.04


def test_killed_executive_leaves_the_sim_arm_at_rest(graph_domain):
    """SIGKILL the executive while the sim arm runs its approach: the arm comes to rest (the bridge's lease)."""
    from kalm_msgs.action import RunSkill

    domain = quiet_domain(graph_domain + 13)  # away from this module's other sim bridge
    standins = [sys.executable, "-m", "tests.kalm_cell.executive.standins"]
    commands = {"bridge": SIM_BRIDGE, "perception": [*standins, "perception"], "policy": [*standins, "policy"],
                "planner": node_command("kalm_planner", "-p", "velocity_scale:=0.1", "-p", "request_time_limit:=5.0"),
                "executive": node_command("kalm_executive", "-p", "candidates:=4")}
    running = {name: start_process(cmd, domain) for name, cmd in commands.items()}
    harness = observer = None
    try:
        wait_for_graph(domain, running, ["/kalm/detect_keypoints", "/kalm/sample_trajectories",
                                         "/kalm/check_feasibility", SEND_GOAL, "/kalm/run_skill/_action/send_goal"])
        observer = Observer(domain)
        harness = RosHarness("executive_kill_client", domain)
        client = harness.action_client(RunSkill, "/kalm/run_skill")
        assert client.wait_for_server(timeout_sec=30)
        feedback = []
        handle = client.send_goal_and_wait(RunSkill.Goal(skill="test-skill", trials=1), 30,
                                           feedback_callback=lambda f: feedback.append(f.feedback.stage))
        assert handle is not None
        moving = wait_for(lambda: np.abs(observer.latest()[2]).max() > MOVING, 90)
        assert moving, f"the arm never moved; stages: {feedback}"
        killed = time.monotonic()
        running["executive"].kill()
        assert observer.at_rest_since(killed) < STOPPED_WITHIN
    finally:
        for closing in (harness, observer):
            if closing is not None:
                closing.close()
        for name, process in running.items():
            output = stop_process(process)
            assert process.returncode in (0, -9), f"{name} exited {process.returncode}:\n{output[-3000:]}"


def test_sim_bridge_stopped_mid_motion_brings_the_arm_to_rest_first(graph_domain):
    from benchmarks.stop_latency import await_line, client_command

    domain = quiet_domain(graph_domain + 19)
    bridge = start_process(SIM_BRIDGE, domain)
    client = None
    try:
        wait_for_graph(domain, {"sim_bridge": bridge}, [SEND_GOAL])
        client = start_process(client_command(0, 0.4, 6.0), domain)
        await_line(client, "EXECUTING")
        time.sleep(1.0)
        bridge.send_signal(signal.SIGINT)
        output, _ = bridge.communicate(timeout=30)
    finally:
        for process in (client, bridge):
            if process is not None:
                stop_process(process)
    assert bridge.returncode == 0, output
    assert "the bridge is shutting down: the arm was brought to rest" in output
