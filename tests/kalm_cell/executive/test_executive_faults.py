"""The executive under faults: anything its execute callback raises aborts the goal naming it, and SIGINT in the
middle of a trial (a wait on a node that does not answer) ends the process within 5 s with exit code 0."""

from __future__ import annotations

import signal
import sys
import time

import pytest

from kalm_msgs.action import RunSkill
from kalm_msgs_py.errors import MessageFormatError
from tests.processes import node_command, start_process, stop_process, wait_for_graph
from tests.ros_harness import FakeGoalHandle, wait_for

STANDINS = [sys.executable, "-m", "tests.kalm_cell.executive.standins"]



@pytest.fixture
def executive():
    import rclpy

    from kalm_cell.executive.node import ExecutiveNode

    rclpy.init(args=["kalm_executive_test"])
    node = ExecutiveNode()
    yield node
    node.destroy_node()
    rclpy.shutdown()


def test_an_error_inside_the_callback_aborts_naming_it(executive, monkeypatch):
    from kalm_cell.executive import node as executive_node

    def malformed(*_args, **_kwargs):
        raise MessageFormatError("keypoints.keypoints[0].position", "not finite")

    monkeypatch.setattr(executive_node.RosBackends, "detect", malformed)
    goal = FakeGoalHandle(RunSkill.Goal(skill="test-skill", trials=1))
    result = executive._run(goal)
    assert goal.ended == "aborted" and not result.success
    assert result.reason == ("executive error: MessageFormatError: keypoints.keypoints[0].position: not finite")
    assert executive._busy.acquire(blocking=False), "the failed goal kept the executive busy"  # the next goal runs


def test_a_bug_without_a_message_still_names_its_type(executive, monkeypatch):
    from kalm_cell.executive import node as executive_node

    monkeypatch.setattr(executive_node, "run_trial", lambda *_a, **_k: 1 / 0)
    goal = FakeGoalHandle(RunSkill.Goal(skill="test-skill", trials=1))
    result = executive._run(goal)
    assert goal.ended == "aborted" and result.reason.startswith("executive error: ZeroDivisionError")


@pytest.mark.graph
def test_sigint_mid_trial_stops_the_executive_within_5_s(graph_domain, ros_module):
    """The stand-in perception takes 30 s to answer; the executive is inside that wait when SIGINT comes."""
    processes = {"perception": start_process([*STANDINS, "perception", "--ros-args", "-p", "delay:=30.0"],
                                             graph_domain),
                 "executive": start_process(node_command("kalm_executive", "-p", "detect_timeout:=40.0"),
                                            graph_domain)}
    try:
        wait_for_graph(graph_domain, processes, ["/kalm/detect_keypoints", "/kalm/run_skill/_action/send_goal"])
        client = ros_module.action_client(RunSkill, "/kalm/run_skill")
        assert client.wait_for_server(timeout_sec=30), "executive not up"
        feedback = []
        handle = client.send_goal_and_wait(RunSkill.Goal(skill="test-skill", trials=1, dry_run=True), 30,
                                           feedback_callback=lambda f: feedback.append(f.feedback))
        assert handle is not None
        assert wait_for(lambda: any(f.stage == "detect" for f in feedback), 30), "the trial never started"
        time.sleep(1.0)  # inside the detection wait
        executive = processes["executive"]
        assert executive.poll() is None
        executive.send_signal(signal.SIGINT)
        started = time.monotonic()
        assert wait_for(lambda: executive.poll() is not None, 10.0, period=0.05), "still running 10 s after SIGINT"
        seconds = time.monotonic() - started
        output = stop_process(executive)
        assert seconds < 5.0 and executive.returncode == 0, f"{seconds:.1f} s, exit {executive.returncode}:\n{output}"
    finally:
        for process in processes.values():
            stop_process(process)
