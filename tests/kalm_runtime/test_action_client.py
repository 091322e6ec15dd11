"""kalm_runtime.action_client: goals whose responses are lost are still settled, by feedback, status or a repeat."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
from rclpy.action import ActionServer

from kalm_msgs.action import RunSkill
from kalm_runtime.action_client import ActionClient
from tests.ros_harness import RosHarness, wait_for

pytestmark = pytest.mark.graph


class _Lossy(ActionClient):
    """Drops the answers named in `drop` on arrival ("first goal": only the first goal response): what a server
    that answered before it had matched this client looks like. Counts the goal requests it sends."""

    def __init__(self, *args, drop: set[str], **kwargs):
        self.drop, self.goal_requests = set(drop), 0
        super().__init__(*args, **kwargs)

    def send_goal_async(self, *args, **kwargs):
        self.goal_requests += 1
        return super().send_goal_async(*args, **kwargs)

    async def execute(self, taken_data):
        if "first goal" in self.drop and "goal" in taken_data:
            self.drop.discard("first goal")
            taken_data.pop("goal")
        for key in self.drop & taken_data.keys():
            taken_data.pop(key)
        return await super().execute(taken_data)


def _serve(harness: RosHarness, action: str, feedback: bool, accept: bool = True):
    from rclpy.action import GoalResponse

    def run(goal_handle):
        if feedback:
            for stage in ("detect", "sample"):
                goal_handle.publish_feedback(RunSkill.Feedback(stage=stage, detail="started"))
                time.sleep(0.2)
        goal_handle.succeed()
        return RunSkill.Result(success=True, reason=f"ran {goal_handle.request.skill}")

    return ActionServer(harness.node, RunSkill, action, execute_callback=run,
                        goal_callback=lambda _goal: GoalResponse.ACCEPT if accept else GoalResponse.REJECT)


@pytest.fixture(scope="module")
def nodes(graph_domain):
    """One server and one client node for the module: each test's action is new, the nodes are not (a node pair
    per test once waited over 20 s for discovery in a fresh-clone `make test`)."""
    server, client = RosHarness("lost_server", graph_domain), RosHarness("lost_client", graph_domain)
    yield server, client
    client.close()
    server.close()


_actions = itertools.count()


@pytest.fixture
def harnesses(nodes):
    """(server, client, a new action name)."""
    return (*nodes, f"/test_lost/run_skill_{next(_actions)}")


def _result(handle, timeout: float = 20.0):
    future = handle.get_result_async()
    deadline = time.monotonic() + timeout
    while not future.done() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert future.done(), "no result"
    return future.result().result


def _lossy(client: RosHarness, action: str, *drop: str) -> _Lossy:
    lossy = _Lossy(client.node, RunSkill, action, drop=set(drop))
    assert lossy.wait_for_server(timeout_sec=20)
    return lossy


def test_a_lost_goal_response_is_taken_as_accepted_once_the_goals_feedback_arrives(harnesses):
    server, client, action = harnesses
    _serve(server, action, feedback=True)
    lossy = _lossy(client, action, "goal", "status")
    heard = []
    handle = lossy.send_goal_and_wait(RunSkill.Goal(skill="s1"), timeout=20.0, feedback_callback=heard.append)
    assert handle is not None and heard and heard[0].feedback.stage == "detect"
    assert _result(handle).reason == "ran s1"


def test_without_feedback_the_goals_status_message_stands_for_its_acceptance(harnesses):
    server, client, action = harnesses
    _serve(server, action, feedback=False)
    lossy = _lossy(client, action, "goal")
    handle = lossy.send_goal_and_wait(RunSkill.Goal(skill="s2"), timeout=20.0)
    assert handle is not None and handle.accepted
    assert _result(handle).reason == "ran s2"


def test_an_accepted_goal_whose_answer_is_lost_is_asked_again_and_found_on_the_server(harnesses):
    server, client, action = harnesses
    _serve(server, action, feedback=False)
    lossy = _lossy(client, action, "first goal", "status")
    handle = lossy.send_goal_and_wait(RunSkill.Goal(skill="s3"), timeout=20.0)
    assert lossy.goal_requests >= 2  # a repeat is turned down (the id is taken); the result request settles it
    assert handle is not None and _result(handle).reason == "ran s3"


def test_a_rejected_goal_whose_answer_is_lost_is_asked_again_and_reported_rejected(harnesses):
    server, client, action = harnesses
    _serve(server, action, feedback=False, accept=False)
    lossy = _lossy(client, action, "first goal")
    assert lossy.send_goal_and_wait(RunSkill.Goal(skill="s4"), timeout=20.0) is None
    assert lossy.goal_requests >= 2  # repeats may be lost too, on fresh nodes


def test_without_any_answer_the_wait_ends_naming_the_action(harnesses):
    server, client, action = harnesses
    _serve(server, action, feedback=False)
    lossy = _lossy(client, action, "goal", "status", "feedback", "result")
    with pytest.raises(TimeoutError, match=rf"{action}: no answer to the goal within 3 s"):
        lossy.send_goal_and_wait(RunSkill.Goal(skill="s5"), timeout=3.0)
    assert lossy.goal_requests >= 2  # sent again after RESEND_AFTER s


@pytest.mark.parametrize("accept", [True, False])
def test_answered_goals_are_accepted_or_rejected_as_the_server_says(harnesses, accept):
    server, client, action = harnesses
    _serve(server, action, feedback=False, accept=accept)
    plain = ActionClient(client.node, RunSkill, action)
    assert plain.wait_for_server(timeout_sec=20)
    handle = plain.send_goal_and_wait(RunSkill.Goal(skill="s6"), timeout=20.0)
    assert (handle is not None) == accept
    if accept:
        assert _result(handle).reason == "ran s6"


def _heartbeats(server: RosHarness, action: str) -> list[tuple[float, bytes]]:
    """(receive time, goal id) of every heartbeat on `action`'s heartbeat topic, heard by the server's node."""
    from unique_identifier_msgs.msg import UUID

    from kalm_runtime.action_client import HEARTBEAT_QOS, heartbeat_topic

    heard: list[tuple[float, bytes]] = []
    server.node.create_subscription(UUID, heartbeat_topic(action), lambda m: heard.append((time.monotonic(),
                                                                                              bytes(m.uuid))),
                                    HEARTBEAT_QOS)
    return heard


def test_a_heartbeat_client_beats_its_goal_id_while_the_goal_runs_and_stops_when_it_ends(harnesses):
    server, client, action = harnesses
    _serve(server, action, feedback=True)  # runs 0.4 s
    heard = _heartbeats(server, action)
    beating = ActionClient(client.node, RunSkill, action, heartbeat=True)
    assert beating.wait_for_server(timeout_sec=20)
    time.sleep(1.0)  # the heartbeat reader and writer match
    handle = beating.send_goal_and_wait(RunSkill.Goal(skill="s7"), timeout=20.0)
    assert handle is not None and _result(handle).reason == "ran s7"
    ended = time.monotonic()
    assert {goal for _, goal in heard} == {bytes(handle.goal_id.uuid)}
    stamps = [t for t, _ in heard]
    assert len(stamps) >= 4 and max(np.diff(stamps)) < 0.25  # 20 Hz, with room for a loaded machine
    time.sleep(1.0)
    assert all(t <= ended + 0.5 for t, _ in heard)  # ended with the goal (its terminal status)
    assert beating._heartbeat.beating == []


def test_a_heartbeat_client_stops_beating_a_rejected_goal(harnesses):
    server, client, action = harnesses
    _serve(server, action, feedback=False, accept=False)
    beating = ActionClient(client.node, RunSkill, action, heartbeat=True)
    assert beating.wait_for_server(timeout_sec=20)
    assert beating.send_goal_and_wait(RunSkill.Goal(skill="s8"), timeout=20.0) is None
    assert wait_for(lambda: beating._heartbeat.beating == [], 5)


def test_a_client_is_whole_before_rclpy_hands_it_to_the_executor(harnesses, monkeypatch):
    """rclpy's __init__ adds the client to the node's waitables; a spinning executor may then hand it the latched
    status of earlier goals at once, and `execute` reads the heartbeat (once an AttributeError that stopped the
    executor: a fresh-clone `make test`'s sim-bridge tests saw their goals go unanswered)."""
    _, client, action = harnesses
    whole: list[bool] = []
    add_waitable = client.node.add_waitable

    def spy(waitable) -> None:
        if isinstance(waitable, ActionClient):
            whole.append(all(hasattr(waitable, n) for n in ("_heartbeat", "_awaited", "_registration_lock")))
        add_waitable(waitable)

    monkeypatch.setattr(client.node, "add_waitable", spy)
    ActionClient(client.node, RunSkill, action, heartbeat=True)
    assert whole == [True]
    # not destroyed here: destroying an action client while its node's executor spins can hand the executor the
    # freed handle ("action client pointer is invalid"); this test's action name is its own, and the client goes
    # with the module's node
