"""The executive through the real graph: stand-in perception/policy processes, the real planner node, the
Franka bridge (armed) and a fake franka_ros2 — every node its own process."""

from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

pytest.importorskip("control_msgs.action", reason="run via scripts/run_tests.sh (test-only control_msgs)")

from std_srvs.srv import SetBool  # noqa: E402

from kalm_msgs.action import RunSkill  # noqa: E402
from tests.processes import node_command, read_records, start_process, stop_process, wait_for_graph  # noqa: E402
from tests.ros_harness import wait_for  # noqa: E402

pytestmark = pytest.mark.graph
POLICY = [sys.executable, "-m", "tests.kalm_cell.executive.standins", "policy"]


@dataclass
class Graph:
    record: Path  # what the fake franka received
    processes: dict[str, subprocess.Popen]
    domain: int


@pytest.fixture(scope="module")
def graph(tmp_path_factory, graph_domain):
    record = tmp_path_factory.mktemp("fake") / "record.jsonl"
    record.touch()
    commands = {
        "fake_franka": [sys.executable, "-m", "tests.kalm_cell.franka.fake_franka", record],
        "perception": [sys.executable, "-m", "tests.kalm_cell.executive.standins", "perception"],
        "policy": POLICY,
        "planner": node_command("kalm_planner", "-p", "velocity_scale:=0.3", "-p", "request_time_limit:=5.0"),
        "bridge": node_command("kalm_franka_bridge", "-p", "armed:=true"),
        # service_wait is short enough that the killed policy is reported within the test's 15 s
        "executive": node_command("kalm_executive", "-p", "service_wait:=8.0", "-p", "candidates:=4"),
    }
    graph = Graph(record, {name: start_process(cmd, graph_domain) for name, cmd in commands.items()}, graph_domain)
    wait_for_graph(graph_domain, graph.processes, services=[
        "/kalm/detect_keypoints", "/kalm/sample_trajectories", "/kalm/check_feasibility",
        "/kalm/execute_trajectory/_action/send_goal", "/kalm/run_skill/_action/send_goal"])
    yield graph
    for name, process in graph.processes.items():
        output = stop_process(process)
        assert process.returncode in (0, -9) or name == "policy", f"{name} exited {process.returncode}:\n{output}"


def _run(ros, skill="test-skill", dry_run=False, cancel_when=None, timeout=90.0):
    client = ros.action_client(RunSkill, "/kalm/run_skill")
    assert client.wait_for_server(timeout_sec=30), "executive not up"
    feedback = []
    handle = client.send_goal_and_wait(RunSkill.Goal(skill=skill, trials=1, dry_run=dry_run), 30,
                                       feedback_callback=lambda f: feedback.append(f.feedback))
    assert handle is not None, "the executive rejected the goal"
    if cancel_when is not None:
        assert wait_for(lambda: any(f.stage == cancel_when for f in feedback), timeout)
        time.sleep(0.5)
        handle.cancel_goal_async()
    result = handle.get_result_async()
    assert wait_for(result.done, timeout), f"no result; feedback: {[f.stage for f in feedback]}"
    return result.result(), feedback


def _motion(record) -> list[str]:
    return [r["kind"] for r in read_records(record)]


def test_skill_runs_end_to_end(graph, ros_module):
    ros = ros_module
    record = graph.record
    outcome, feedback = _run(ros)
    assert outcome.result.success, outcome.result.reason
    assert outcome.result.trials_succeeded == 1 and len(outcome.result.stage_times) == 4
    stages = [f.stage for f in feedback if f.detail == "started"]
    assert stages == ["detect", "sample", "feasibility", "approach", "execute"]
    assert "trajectory" in _motion(record) and "grasp" in _motion(record)


def test_dry_run_moves_nothing(graph, ros_module):
    ros = ros_module
    record = graph.record
    before = len(_motion(record))
    outcome, _ = _run(ros, dry_run=True)
    assert outcome.result.success, outcome.result.reason
    assert len(_motion(record)) == before


def test_skill_of_another_task_is_rejected_before_motion(graph, ros_module):
    ros = ros_module
    record = graph.record
    before = len(_motion(record))
    outcome, _ = _run(ros, skill="drawer-open")
    assert not outcome.result.success and "refusing to run another task's skill" in outcome.result.reason
    assert len(_motion(record)) == before


def test_no_feasible_candidate_fails_without_motion(graph, ros_module):
    ros = ros_module
    record = graph.record
    before = len(_motion(record))
    ros.call(SetBool, "/standin_policy/reachable", SetBool.Request(data=False))
    try:
        outcome, _ = _run(ros)
    finally:
        ros.call(SetBool, "/standin_policy/reachable", SetBool.Request(data=True))
    assert not outcome.result.success and outcome.result.reason.startswith("feasibility: no feasible candidate")
    assert len(_motion(record)) == before


def test_the_planner_checks_against_the_frame_the_keypoints_came_from(graph, ros_module):
    """The executive reads no camera: the collision scene is the depth frame in perception's answer."""
    ros = ros_module
    ros.call(SetBool, "/standin_perception/bad_scene", SetBool.Request(data=True))
    try:
        outcome, _ = _run(ros, dry_run=True)
    finally:
        ros.call(SetBool, "/standin_perception/bad_scene", SetBool.Request(data=False))
    assert not outcome.result.success and "depth is 8x6 but camera_info says 640x480" in outcome.result.reason


def test_cancel_during_execution_stops_the_arm(graph, ros_module):
    ros = ros_module
    record = graph.record
    before = len(_motion(record))
    outcome, _ = _run(ros, cancel_when="execute")
    assert not outcome.result.success and "cancel" in outcome.result.reason
    sent = _motion(record)[before:]
    # stopped either mid-segment (the controller goal was cancelled) or between steps (nothing more was sent):
    # a full run sends approach + two execution segments around the grasp
    assert "cancel" in sent or sent.count("trajectory") < 3, sent


def test_killed_policy_fails_naming_it_then_recovers(graph, ros_module):
    ros = ros_module
    record, processes = graph.record, graph.processes
    stop_process(processes["policy"])
    before = len(_motion(record))
    started = time.monotonic()
    outcome, _ = _run(ros)
    assert time.monotonic() - started < 15.0
    assert not outcome.result.success and outcome.result.reason.startswith("sample: policy service")
    assert len(_motion(record)) == before
    processes["policy"] = start_process(POLICY, graph.domain)
    assert wait_for(lambda: _run(ros, dry_run=True)[0].result.success, 60, period=1.0)
