"""The executive just after start-up, before the arm's first joint state: it waits a bounded time for one (a graph
launched together races), then fails naming the topic. No planner or bridge runs here: a trial that got its joint
state goes on to the planner and fails there, naming it."""

from __future__ import annotations

import sys

import pytest
from sensor_msgs.msg import JointState

from kalm_msgs.action import RunSkill
from kalm_planner.description import FR3_JOINT_NAMES, READY_POSE
from tests.processes import node_command, running_graph
from tests.ros_harness import wait_for

pytestmark = pytest.mark.graph
STANDINS = [sys.executable, "-m", "tests.kalm_cell.executive.standins"]


@pytest.fixture(scope="module")
def graph(graph_domain):
    commands = {
        "perception": [*STANDINS, "perception"],
        "policy": [*STANDINS, "policy"],
        "executive": node_command("kalm_executive", "-p", "joint_state_wait:=3.0", "-p", "service_wait:=2.0",
                                  "-p", "candidates:=2"),
    }
    with running_graph(graph_domain, commands, services=[
        "/kalm/detect_keypoints", "/kalm/sample_trajectories", "/kalm/run_skill/_action/send_goal"]) as processes:
        yield processes


def _send(ros, feedback: list):
    client = ros.action_client(RunSkill, "/kalm/run_skill")
    assert client.wait_for_server(timeout_sec=30), "executive not up"
    handle = client.send_goal_and_wait(RunSkill.Goal(skill="test-skill", trials=1, dry_run=True), 30,
                                       feedback_callback=lambda f: feedback.append(f.feedback))
    assert handle is not None, "the executive rejected the goal"
    return handle.get_result_async()


def test_without_a_joint_state_the_trial_fails_naming_the_topic(graph, ros_module):
    result = _send(ros_module, [])
    assert wait_for(result.done, 30)
    reason = result.result().result.reason
    assert reason == "feasibility: no joint state on /joint_states within 3.0 s (is the arm bridge up?)"


def test_a_joint_state_arriving_during_the_wait_is_used(graph, ros_module):
    publisher = ros_module.node.create_publisher(JointState, "/joint_states", 10)
    assert wait_for(lambda: publisher.get_subscription_count() > 0, 30), "executive never subscribed"
    feedback = []
    result = _send(ros_module, feedback)
    assert wait_for(lambda: any(f.stage == "feasibility" for f in feedback), 30)
    publisher.publish(JointState(name=list(FR3_JOINT_NAMES), position=list(READY_POSE)))
    assert wait_for(result.done, 30)
    # past the joint-state wait: the planner (not running here) is what it now fails on
    assert result.result().result.reason.startswith(
        "feasibility: planner service /kalm/check_feasibility is not available after 2.0 s")
