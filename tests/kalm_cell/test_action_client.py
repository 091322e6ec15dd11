"""kalm_cell.action_client: a goal whose response is lost still runs to its result once its feedback arrives."""

from __future__ import annotations

import time

import pytest
from rclpy.action import ActionServer

from kalm_cell.action_client import ActionClient
from kalm_msgs.action import RunSkill
from tests.ros_harness import RosHarness

pytestmark = pytest.mark.graph


class _LosesGoalResponses(ActionClient):
    """Every goal response is dropped on arrival (what a server that answered before it matched us looks like)."""

    async def execute(self, taken_data):
        taken_data.pop("goal", None)
        return await super().execute(taken_data)


def _serve(harness: RosHarness, feedback: bool, accept: bool = True):
    from rclpy.action import GoalResponse

    def run(goal_handle):
        if feedback:
            for stage in ("detect", "sample"):
                goal_handle.publish_feedback(RunSkill.Feedback(stage=stage, detail="started"))
                time.sleep(0.2)
        goal_handle.succeed()
        return RunSkill.Result(success=True, reason=f"ran {goal_handle.request.skill}")

    return ActionServer(harness.node, RunSkill, "/test_lost/run_skill", execute_callback=run,
                        goal_callback=lambda _goal: GoalResponse.ACCEPT if accept else GoalResponse.REJECT)


@pytest.fixture
def harnesses(graph_domain):
    server, client = RosHarness("lost_server", graph_domain), RosHarness("lost_client", graph_domain)
    yield server, client
    client.close()
    server.close()


def _result(handle, timeout: float = 20.0):
    future = handle.get_result_async()
    deadline = time.monotonic() + timeout
    while not future.done() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert future.done(), "no result"
    return future.result().result


def test_a_lost_goal_response_is_taken_as_accepted_once_the_goals_feedback_arrives(harnesses):
    server, client = harnesses
    _serve(server, feedback=True)
    lossy = _LosesGoalResponses(client.node, RunSkill, "/test_lost/run_skill")
    assert lossy.wait_for_server(timeout_sec=20)
    heard = []
    handle = lossy.send_goal_and_wait(RunSkill.Goal(skill="s1"), timeout=20.0, feedback_callback=heard.append)
    assert handle is not None and heard and heard[0].feedback.stage == "detect"
    assert _result(handle).reason == "ran s1"


def test_without_a_response_or_feedback_the_wait_ends_naming_the_action(harnesses):
    server, client = harnesses
    _serve(server, feedback=False)
    lossy = _LosesGoalResponses(client.node, RunSkill, "/test_lost/run_skill")
    assert lossy.wait_for_server(timeout_sec=20)
    with pytest.raises(TimeoutError, match="/test_lost/run_skill: no answer to the goal within 2 s"):
        lossy.send_goal_and_wait(RunSkill.Goal(skill="s2"), timeout=2.0)


def test_answered_goals_are_accepted_or_rejected_as_the_server_says(harnesses):
    server, client = harnesses
    _serve(server, feedback=False, accept=False)
    plain = ActionClient(client.node, RunSkill, "/test_lost/run_skill")
    assert plain.wait_for_server(timeout_sec=20)
    assert plain.send_goal_and_wait(RunSkill.Goal(skill="s3"), timeout=20.0) is None
