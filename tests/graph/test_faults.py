"""Fault injection: each node of a running cell is SIGKILLed in the middle of a trial; the trial, run through the
`CellClient` path `kalm run --no-launch` uses, fails naming that node within 10 s; the node is started again and
the next trial runs to a result. The executive's own wait on a killed node ends naming it too.

The cell is the executive tests' one (tests/kalm_cell/executive/test_executive_graph.py): stand-in perception and
policy (each answer delayed by DELAY s, so that a trial can be caught inside their stage), the real planner,
executive and Franka bridge (armed) against the fake franka_ros2; every node its own process, one graph for the
module. `pytest -s` prints the time from the kill to the named failure (docs/benchmarks.md, fault latency).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest

pytest.importorskip("control_msgs.action", reason="run via scripts/run_tests.sh (test-only control_msgs)")

from kalm_msgs.action import RunSkill  # noqa: E402
from tests.processes import node_command, start_process, stop_process, wait_for_graph  # noqa: E402
from tests.ros_harness import wait_for  # noqa: E402

pytestmark = pytest.mark.graph
DELAY = 1.5  # s each stand-in answer waits
NAMED_WITHIN = 10.0  # s from the kill to a failure naming the node (issue 23)
STANDINS = [sys.executable, "-m", "tests.kalm_cell.executive.standins"]
COMMANDS = {
    "fake_franka": None,  # needs the module's record path: see `cell`
    "perception": [*STANDINS, "perception", "--ros-args", "-p", f"delay:={DELAY}"],
    "policy": [*STANDINS, "policy", "--ros-args", "-p", f"delay:={DELAY}"],
    "planner": node_command("kalm_planner", "-p", "velocity_scale:=0.3", "-p", "request_time_limit:=5.0"),
    "bridge": node_command("kalm_franka_bridge", "-p", "armed:=true"),
    "executive": node_command("kalm_executive", "-p", "candidates:=4", "-p", "service_wait:=20.0",
                              "-p", "detect_timeout:=30.0", "-p", "sample_timeout:=30.0",
                              "-p", "feasibility_timeout:=30.0"),
}
SERVICES = ["/kalm/detect_keypoints", "/kalm/sample_trajectories", "/kalm/check_feasibility",
            "/kalm/execute_trajectory/_action/send_goal", "/kalm/run_skill/_action/send_goal"]
# node killed -> (its node name on the graph, the stage during which it is killed). The planner answers within
# a second, so it is killed while the trial waits for the policy: the trial then reaches it dead.
VICTIMS = {"perception": ("standin_perception", "detect"), "policy": ("standin_policy", "sample"),
           "planner": ("kalm_planner", "sample"), "bridge": ("franka_bridge", "execute")}
# The stand-ins' time limits are long (30 s) so that only a lost node, not a time limit, ends a wait within 10 s.


@pytest.fixture(scope="module")
def cell(tmp_path_factory, graph_domain):
    from kalm_cell.cell_client import CellClient

    record = tmp_path_factory.mktemp("fake") / "record.jsonl"
    record.touch()
    commands = dict(COMMANDS, fake_franka=[sys.executable, "-m", "tests.kalm_cell.franka.fake_franka", record])
    processes = {name: start_process(cmd, graph_domain) for name, cmd in commands.items()}
    previous = os.environ.get("ROS_DOMAIN_ID")
    os.environ["ROS_DOMAIN_ID"] = str(graph_domain)  # the client's context reads it
    try:
        wait_for_graph(graph_domain, processes, services=SERVICES, timeout=120.0)
        with CellClient("fault_cli") as client:
            client.wait_for_graph(timeout=60.0, simulator=False)
            yield client, processes, graph_domain
    finally:
        os.environ["ROS_DOMAIN_ID"] = previous or ""
        for name, process in processes.items():
            output = stop_process(process)
            assert process.returncode in (0, -9), f"{name} exited {process.returncode}:\n{output}"


def _kill_during(stage: str, process: subprocess.Popen, killed_at: list[float]):
    """A feedback callback that SIGKILLs `process` once the trial reports `stage` started."""
    def on_feedback(feedback) -> None:
        if feedback.stage == stage and feedback.detail == "started" and not killed_at:
            time.sleep(0.3)  # inside the stage's wait
            process.send_signal(signal.SIGKILL)
            killed_at.append(time.monotonic())

    return on_feedback


def _relaunch(processes: dict, name: str, domain: int) -> None:
    processes[name].wait(timeout=10)
    processes[name] = start_process(COMMANDS[name], domain)
    wait_for_graph(domain, processes, services=SERVICES, timeout=120.0)


@pytest.mark.parametrize("victim", list(VICTIMS))
def test_a_killed_node_is_named_within_10_s_then_the_next_trial_runs(cell, victim):
    from kalm_cell.cell_client import NodeGone

    client, processes, domain = cell
    node, stage = VICTIMS[victim]
    killed_at: list[float] = []
    with pytest.raises(NodeGone) as fault:
        record = client.run_trial("test-skill", seed=1, on_feedback=_kill_during(stage, processes[victim], killed_at),
                                  timeout=120.0)
        pytest.fail(f"the trial ended without a fault ({'killed' if killed_at else 'never reached ' + stage}): "
                    f"{record}")
    seconds = time.monotonic() - killed_at[0]
    print(f"\nfault latency: {victim} ({node}) SIGKILLed during {stage}: named after {seconds:.2f} s: {fault.value}")
    assert f"/{node} " in str(fault.value) and fault.value.node == f"/{node}", str(fault.value)
    assert seconds < NAMED_WITHIN, f"{seconds:.1f} s: {fault.value}"
    _relaunch(processes, victim, domain)
    client.wait_for_graph(timeout=60.0, simulator=False)
    record = client.run_trial("test-skill", seed=2, timeout=120.0)  # a result, whatever it is: no NodeGone
    assert record.reason or record.executive_success, record


def test_the_executive_names_a_node_killed_during_its_wait(cell, ros_module):
    _, processes, domain = cell
    client = ros_module.action_client(RunSkill, "/kalm/run_skill")
    assert client.wait_for_server(timeout_sec=30), "executive not up"
    killed_at: list[float] = []
    kill = _kill_during("sample", processes["policy"], killed_at)
    handle = client.send_goal_and_wait(RunSkill.Goal(skill="test-skill", trials=1, dry_run=True), 30,
                                       feedback_callback=lambda f: threading.Thread(target=kill,
                                                                                    args=(f.feedback,)).start())
    assert handle is not None
    result = handle.get_result_async()
    assert wait_for(result.done, 60.0), "no result from the executive"
    seconds = time.monotonic() - killed_at[0]
    reason = result.result().result.reason
    print(f"\nexecutive: policy SIGKILLed during sample: its result named it after {seconds:.2f} s: {reason}")
    assert reason.startswith("sample: policy: node /standin_policy (serving service /kalm/sample_trajectories) "
                             "left the graph"), reason
    assert seconds < NAMED_WITHIN
    _relaunch(processes, "policy", domain)
