"""The Franka bridge against a fake franka_ros2 in another process (the real interfaces, no arm)."""

from __future__ import annotations

import sys
import time

import numpy as np
import pytest

control_msgs = pytest.importorskip("control_msgs.action", reason="run via scripts/run_tests.sh (builds the "
                                   "test-only control_msgs / franka_msgs workspace)")

from std_srvs.srv import SetBool  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402

from kalm_msgs.action import ExecuteTrajectory  # noqa: E402
from kalm_msgs_py.trajectory import (  # noqa: E402
    JointTrajectoryData,
    data_to_joint_trajectory,
    joint_trajectory_to_data,
    make_trajectory,
)
from kalm_planner.description import FR3_JOINT_NAMES, READY_POSE  # noqa: E402
from tests.processes import node_command, read_records, start_process, stop_process, wait_for_graph  # noqa: E402
from tests.ros_harness import wait_for  # noqa: E402

pytestmark = pytest.mark.graph


@pytest.fixture(scope="module")
def cell(tmp_path_factory, graph_domain):
    """fake franka + an armed bridge + a dry-run bridge (separate node names and action names)."""
    record = tmp_path_factory.mktemp("fake") / "record.jsonl"
    record.touch()
    fake = start_process([sys.executable, "-m", "tests.kalm_cell.franka.fake_franka", record], graph_domain)
    # client_lease 1.0 s: this test process is the goals' client, and on 2 loaded cores (two test workers, a
    # rendering sim cell beside) its heartbeats once paused past the default 0.3 s mid-motion; the lease itself is
    # tested against separate client processes (tests/graph/test_liveness.py, benchmarks/stop_latency.py)
    armed = start_process(node_command("kalm_franka_bridge", "-r", "__node:=armed_bridge", "-p", "armed:=true",
                                       "-p", "execution_margin:=1.5", "-p", "server_timeout:=5.0",
                                       "-p", "client_lease:=1.0"), graph_domain)
    dry = start_process(node_command("kalm_franka_bridge", "-r", "__node:=dry_bridge",
                                     "-p", "action_name:=/dry/execute_trajectory"), graph_domain)
    processes = {"fake": fake, "armed": armed, "dry": dry}
    wait_for_graph(graph_domain, processes, ["/fr3_arm_controller/follow_joint_trajectory/_action/send_goal",
                                             "/kalm/execute_trajectory/_action/send_goal",
                                             "/dry/execute_trajectory/_action/send_goal"])
    yield record
    outputs = {name: stop_process(p) for name, p in (("armed", armed), ("dry", dry), ("fake", fake))}
    for name, process in (("armed", armed), ("dry", dry), ("fake", fake)):
        assert process.returncode == 0, f"{name} exited {process.returncode}:\n{outputs[name]}"


def _trajectory(delta: float = 0.2, duration: float = 1.0, points: int = 21, names=FR3_JOINT_NAMES):
    shape = 0.5 - 0.5 * np.cos(np.linspace(0, np.pi, points))
    q = READY_POSE + np.outer(shape, np.full(7, delta))
    return make_trajectory(names, q, np.linspace(0.0, duration, points))


def _send(ros, trajectory, gripper=(), action="/kalm/execute_trajectory", cancel_after=None, during=None):
    client = ros.action_client(ExecuteTrajectory, action, heartbeat=True)
    assert client.wait_for_server(timeout_sec=30), f"{action} not served"
    goal = ExecuteTrajectory.Goal(trajectory=data_to_joint_trajectory(trajectory), gripper=list(gripper))
    feedback = []
    handle = client.send_goal_and_wait(goal, 30, feedback_callback=lambda f: feedback.append(f.feedback))
    if handle is None:
        return None, feedback
    if during is not None:
        during(feedback)
    if cancel_after is not None:
        time.sleep(cancel_after)
        handle.cancel_goal_async()
    result_future = handle.get_result_async()
    assert wait_for(result_future.done, 60)
    return result_future.result(), feedback


def _at_rest_at_start(ros, cell):
    """Bring the fake arm back to the ready pose so every test starts from the same state."""
    current = _settled_joint_state(ros)
    if np.abs(current - READY_POSE).max() < 1e-3:
        return
    back = make_trajectory(FR3_JOINT_NAMES, np.linspace(current, READY_POSE, 11), np.linspace(0, 1.5, 11))
    outcome, _ = _send(ros, back)
    assert outcome.result.success, outcome.result.message


def _latest_joint_state(ros) -> np.ndarray:
    """Arm positions of the newest /joint_states (one subscription per node, kept for the module)."""
    from sensor_msgs.msg import JointState

    if "joint_states" not in ros.__dict__:
        ros.joint_states = []
        ros.node.create_subscription(JointState, "/joint_states", ros.joint_states.append, 10)
    received = ros.joint_states
    count = len(received)
    assert wait_for(lambda: len(received) > count, 30), "no /joint_states from the fake franka"
    index = {n: i for i, n in enumerate(received[-1].name)}
    return np.array([received[-1].position[index[n]] for n in FR3_JOINT_NAMES])


def _settled_joint_state(ros, timeout: float = 10.0) -> np.ndarray:
    """Arm positions once two successive /joint_states agree.

    Messages queued before a goal ended (done or cancelled) can still arrive after it on a loaded machine; the
    newest one read at once may be a stale, still-moving position. A moving arm never settles before its
    trajectory ends, which the cancel test's part-way check catches.
    """
    deadline = time.monotonic() + timeout
    previous = _latest_joint_state(ros)
    while time.monotonic() < deadline:
        current = _latest_joint_state(ros)
        if np.abs(current - previous).max() <= 1e-9:
            return current
        previous = current
    raise AssertionError(f"/joint_states still changing after {timeout} s")


def _set(ros, flag: str, value: bool) -> None:
    ros.call(SetBool, f"/fake_franka/{flag}", SetBool.Request(data=value))


def test_armed_execution_sends_exactly_the_checked_segments_and_gripper(cell, ros_module):
    ros = ros_module
    _at_rest_at_start(ros, cell)
    trajectory = _trajectory()
    gripper = np.where(np.arange(21) < 10, 1.0, 0.0)  # close at waypoint 10
    before = len(read_records(cell))
    outcome, feedback = _send(ros, trajectory, gripper)
    assert outcome.result.success, outcome.result.message
    assert outcome.result.points_executed == 21
    sent = read_records(cell)[before:]
    kinds = [r["kind"] for r in sent]
    assert kinds == ["trajectory", "grasp", "trajectory"]
    np.testing.assert_array_equal(np.array(sent[0]["positions"]), trajectory.positions[:11])
    np.testing.assert_array_equal(np.array(sent[2]["positions"]), trajectory.positions[10:])
    np.testing.assert_allclose(sent[2]["times"], trajectory.times[10:] - trajectory.times[10], atol=1e-9)
    assert sent[1]["force"] == 30.0 and sent[1]["width"] == 0.0
    assert feedback and max(f.progress for f in feedback) > 0.5
    np.testing.assert_allclose(_settled_joint_state(ros), trajectory.positions[-1], atol=1e-6)


def test_unsafe_trajectory_is_rejected_and_nothing_is_sent(cell, ros_module):
    ros = ros_module
    _at_rest_at_start(ros, cell)
    before = len(read_records(cell))
    outcome, _ = _send(ros, _trajectory(delta=0.8, duration=0.2))
    assert not outcome.result.success
    assert "rejected by the safety layer" in outcome.result.message and "joint velocity" in outcome.result.message
    assert read_records(cell)[before:] == []


def test_controller_rejection_is_reported(cell, ros_module):
    ros = ros_module
    _at_rest_at_start(ros, cell)
    _set(ros, "reject_goals", True)
    try:
        outcome, _ = _send(ros, _trajectory())
    finally:
        _set(ros, "reject_goals", False)
    assert not outcome.result.success and "rejected the trajectory" in outcome.result.message


def test_cancel_stops_the_arm(cell, ros_module):
    ros = ros_module
    _at_rest_at_start(ros, cell)
    before = len(read_records(cell))
    outcome, _ = _send(ros, _trajectory(delta=0.3, duration=3.0, points=31), cancel_after=0.7)
    assert outcome.status == 5 and "cancelled" in outcome.result.message  # GoalStatus.CANCELED
    assert [r["kind"] for r in read_records(cell)[before:]] == ["trajectory", "cancel"]
    stopped = _settled_joint_state(ros)
    time.sleep(0.3)
    np.testing.assert_allclose(_latest_joint_state(ros), stopped, atol=1e-9)  # not moving any more
    assert np.abs(stopped - READY_POSE).max() < 0.25  # stopped part-way


def test_preemption_by_another_controller_client_fails_the_goal(cell, ros_module):
    ros = ros_module
    _at_rest_at_start(ros, cell)
    other = ros.action_client(control_msgs.FollowJointTrajectory, "/fr3_arm_controller/follow_joint_trajectory")
    assert other.wait_for_server(timeout_sec=30)  # discovered before the race starts
    accepted = []

    def preempt(feedback) -> None:
        assert wait_for(lambda: feedback, 20), "the controller never started the bridge's trajectory"
        hold = make_trajectory(FR3_JOINT_NAMES, [_latest_joint_state(ros)] * 2, [0.0, 0.1])
        goal = control_msgs.FollowJointTrajectory.Goal(trajectory=data_to_joint_trajectory(hold))
        assert other.send_goal_and_wait(goal, 10) is not None  # the fake controller is an rclpy server
        accepted.append(True)

    outcome, _ = _send(ros, _trajectory(delta=0.3, duration=6.0, points=31), during=preempt)
    assert accepted
    assert not outcome.result.success
    assert "aborted the trajectory" in outcome.result.message and "preempted" in outcome.result.message
    assert "error recovery action_server/error_recovery succeeded" in outcome.result.message  # an abort is a fault


def test_stalled_controller_times_out_and_is_cancelled(cell, ros_module):
    ros = ros_module
    _at_rest_at_start(ros, cell)
    _set(ros, "stall", True)
    try:
        before = len(read_records(cell))
        outcome, _ = _send(ros, _trajectory(duration=0.5))
    finally:
        _set(ros, "stall", False)
    assert not outcome.result.success and "did not finish within 2.0 s" in outcome.result.message
    assert [r["kind"] for r in read_records(cell)[before:]] == ["trajectory", "cancel"]


def test_stale_joint_states_block_motion(cell, ros_module):
    ros = ros_module
    _at_rest_at_start(ros, cell)
    _set(ros, "publish_joint_states", False)
    try:
        time.sleep(1.0)
        before = len(read_records(cell))
        outcome, _ = _send(ros, _trajectory())
    finally:
        _set(ros, "publish_joint_states", True)
    assert not outcome.result.success and "stale joint state" in outcome.result.message
    assert read_records(cell)[before:] == []


def test_dry_run_checks_publishes_and_sends_nothing(cell, ros_module):
    ros = ros_module
    _at_rest_at_start(ros, cell)
    from kalm_cell.franka.bridge_node import LATCHED

    planned = []
    ros.node.create_subscription(JointTrajectory, "/dry_bridge/planned", planned.append, LATCHED)
    before = len(read_records(cell))
    trajectory = _trajectory()
    outcome, _ = _send(ros, trajectory, action="/dry/execute_trajectory")
    assert outcome.result.success and outcome.result.message.startswith("dry run")
    assert read_records(cell)[before:] == []
    assert wait_for(lambda: planned, 10)
    np.testing.assert_array_equal(joint_trajectory_to_data(planned[-1]).positions, trajectory.positions)


def test_dry_run_checks_a_follow_up_from_where_the_previous_dry_run_ended(cell, ros_module):
    ros = ros_module
    _at_rest_at_start(ros, cell)
    approach = _trajectory(delta=0.2)
    follow_up = make_trajectory(FR3_JOINT_NAMES, np.linspace(approach.positions[-1], approach.positions[-1] + 0.1, 11),
                                np.linspace(0.0, 1.0, 11))
    elsewhere = make_trajectory(FR3_JOINT_NAMES, np.linspace(READY_POSE + 0.4, READY_POSE + 0.5, 11),
                                np.linspace(0.0, 1.0, 11))
    before = len(read_records(cell))
    for trajectory in (approach, follow_up):
        outcome, _ = _send(ros, trajectory, action="/dry/execute_trajectory")
        assert outcome.result.success, outcome.result.message
    outcome, _ = _send(ros, elsewhere, action="/dry/execute_trajectory")
    assert not outcome.result.success and "rejected by the safety layer" in outcome.result.message
    assert read_records(cell)[before:] == []


def test_each_arm_segment_reaches_the_controller_at_rest(cell, ros_module):
    """The fake controller, like joint_trajectory_controller by default, rejects a trajectory that ends moving."""
    ros = ros_module
    _at_rest_at_start(ros, cell)
    plain = _trajectory()
    moving = JointTrajectoryData(plain.names, plain.positions, plain.times, np.full((21, 7), 0.05),
                                 np.full((21, 7), 0.01))
    before = len(read_records(cell))
    outcome, _ = _send(ros, moving, np.where(np.arange(21) < 10, 1.0, 0.0))
    assert outcome.result.success, outcome.result.message
    sent = read_records(cell)[before:]
    assert [r["kind"] for r in sent if r["kind"] != "move"] == ["trajectory", "grasp", "trajectory"]  # move: opens
    first, second = [r for r in sent if r["kind"] == "trajectory"]
    for segment in (first, second):
        for values in (np.array(segment["velocities"]), np.array(segment["accelerations"])):
            np.testing.assert_array_equal(values[-1], 0.0)
    np.testing.assert_array_equal(np.array(second["velocities"])[0], 0.0)  # it starts where the arm rested
    np.testing.assert_array_equal(np.array(first["velocities"])[:-1], 0.05)  # between the cuts, as the goal gave


def _from_here_to_ready(ros):
    current = _settled_joint_state(ros)
    return make_trajectory(FR3_JOINT_NAMES, np.linspace(current, READY_POSE, 11), np.linspace(0.0, 1.5, 11))


def test_a_reflex_fails_the_goal_the_bridge_recovers_and_the_next_goal_runs(cell, ros_module):
    from tests.kalm_cell.franka.fake_franka import REFLEX_ERROR

    ros = ros_module
    _at_rest_at_start(ros, cell)
    _set(ros, "reflex", True)  # the fake's next arm goal aborts part-way
    before = len(read_records(cell))
    outcome, _ = _send(ros, _trajectory(delta=0.3, duration=2.0))
    message = outcome.result.message
    assert outcome.status == 6 and not outcome.result.success  # GoalStatus.ABORTED
    assert f"arm controller aborted the trajectory (error_code -1: {REFLEX_ERROR})" in message
    assert "error recovery action_server/error_recovery succeeded" in message
    sent = read_records(cell)[before:]
    assert [r["kind"] for r in sent] == ["trajectory", "error_recovery"] and sent[1]["succeeded"]
    assert np.abs(_settled_joint_state(ros) - READY_POSE).max() < 0.2  # stopped part-way, not resumed
    before = len(read_records(cell))
    outcome, _ = _send(ros, _from_here_to_ready(ros))  # recovered: the next goal runs, no further recovery
    assert outcome.result.success, outcome.result.message
    assert [r["kind"] for r in read_records(cell)[before:]] == ["trajectory"]


def test_a_failed_recovery_refuses_goals_until_a_recovery_succeeds(cell, ros_module):
    ros = ros_module
    _at_rest_at_start(ros, cell)
    _set(ros, "recovery_fails", True)
    try:
        _set(ros, "reflex", True)
        before = len(read_records(cell))
        outcome, _ = _send(ros, _trajectory(delta=0.3, duration=2.0))
        assert "aborted the trajectory" in outcome.result.message
        assert "error recovery action_server/error_recovery failed" in outcome.result.message
        assert "further goals are refused until an error recovery succeeds" in outcome.result.message
        assert [(r["kind"], r.get("succeeded")) for r in read_records(cell)[before:]] == [
            ("trajectory", None), ("error_recovery", False)]
        stopped = _settled_joint_state(ros)
        before = len(read_records(cell))
        outcome, _ = _send(ros, _from_here_to_ready(ros))
        assert not outcome.result.success
        assert outcome.result.message.startswith("refused, not sent: the arm has not recovered from an earlier "
                                                 "abort (arm controller aborted the trajectory")
        assert [r["kind"] for r in read_records(cell)[before:]] == ["error_recovery"]  # retried; nothing sent
        np.testing.assert_allclose(_settled_joint_state(ros), stopped, atol=1e-9)
    finally:
        _set(ros, "recovery_fails", False)
    before = len(read_records(cell))
    outcome, _ = _send(ros, _from_here_to_ready(ros))
    assert outcome.result.success, outcome.result.message
    assert [(r["kind"], r.get("succeeded")) for r in read_records(cell)[before:]] == [
        ("error_recovery", True), ("trajectory", None)]


def _recover_the_fake(ros) -> None:
    from franka_msgs.action import ErrorRecovery

    client = ros.action_client(ErrorRecovery, "/action_server/error_recovery")
    assert client.wait_for_server(timeout_sec=30)
    handle = client.send_goal_and_wait(ErrorRecovery.Goal(), 30)
    assert handle is not None and handle.accepted
    result = handle.get_result_async()
    assert wait_for(result.done, 30) and result.result().status == 4


def test_without_error_recovery_an_abort_refuses_every_goal_until_restart(cell, ros_module, graph_domain):
    ros = ros_module
    _at_rest_at_start(ros, cell)
    bridge = start_process(node_command("kalm_franka_bridge", "-r", "__node:=no_recovery_bridge",
                                        "-p", "armed:=true", "-p", "error_recovery:=false",
                                        "-p", "action_name:=/no_recovery/execute_trajectory",
                                        "-p", "execution_margin:=1.5", "-p", "server_timeout:=5.0"), graph_domain)
    try:
        wait_for_graph(graph_domain, {"bridge": bridge}, ["/no_recovery/execute_trajectory/_action/send_goal"])
        _set(ros, "reflex", True)
        before = len(read_records(cell))
        outcome, _ = _send(ros, _trajectory(delta=0.3, duration=2.0), action="/no_recovery/execute_trajectory")
        assert "aborted the trajectory" in outcome.result.message
        assert "error_recovery:=false: further goals are refused until the bridge is restarted" in \
            outcome.result.message
        assert [r["kind"] for r in read_records(cell)[before:]] == ["trajectory"]  # no recovery called
        _recover_the_fake(ros)  # by hand, as an operator would
        before = len(read_records(cell))
        outcome, _ = _send(ros, _from_here_to_ready(ros), action="/no_recovery/execute_trajectory")
        assert not outcome.result.success and outcome.result.message.startswith("refused, not sent")
        assert "restart the bridge" in outcome.result.message
        assert read_records(cell)[before:] == []  # no recovery tried, nothing sent
    finally:
        output = stop_process(bridge)
    assert bridge.returncode == 0, output
