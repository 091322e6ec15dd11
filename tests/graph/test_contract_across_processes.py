"""kalm_msgs service and action calls between two processes (client here, server in a child process)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from kalm_msgs.action import Distill
from kalm_msgs.srv import SampleTrajectories
from kalm_msgs_py.kalm_types import Keypoint, KeypointSet, keypoint_set_to_msg, msg_to_candidates
from kalm_runtime.action_client import ActionClient
from kalm_runtime.service_call import call_with_resend
from tests.processes import running
from tests.ros_harness import wait_for

pytestmark = pytest.mark.graph
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def server_process():
    with running([sys.executable, "-m", "tests.graph.contract_server"]) as process:
        yield process


def _wait_result(future, timeout=30.0):
    assert wait_for(future.done, timeout=timeout), "no answer from the server process"
    return future.result()


def test_sample_trajectories_service(server_process, ros):
    client = ros.node.create_client(SampleTrajectories, "/kalm/sample_trajectories")
    assert client.wait_for_service(timeout_sec=30.0), "service did not appear"
    keypoints = KeypointSet("drawer-open", [Keypoint(i, np.array([0.5, 0.1 * i, 0.2])) for i in range(3)])
    request = SampleTrajectories.Request(keypoints=keypoint_set_to_msg(keypoints), num_samples=5, seed=1)
    response = call_with_resend(client, request, timeout=30.0, resend_after=10.0)
    assert response is not None, "no answer from the server process"
    assert response.success, response.message
    candidates = msg_to_candidates(response.candidates)
    assert len(candidates) == 5
    np.testing.assert_allclose(candidates[0].poses[-1, :3, 3], keypoints.positions().mean(axis=0), atol=1e-9)
    assert [round(c.score, 3) for c in candidates] == [1.0, 0.9, 0.8, 0.7, 0.6]


def test_distill_action_streams_feedback_and_result(server_process, ros):
    client = ActionClient(ros.node, Distill, "/kalm/distill")
    assert client.wait_for_server(timeout_sec=30.0), "action server did not appear"
    feedback: list[Distill.Feedback] = []
    goal = Distill.Goal(task="open the drawer", demo_paths=["a", "b"], skill_name="drawer")
    handle = client.send_goal_and_wait(goal, 30.0, feedback_callback=lambda f: feedback.append(f.feedback))
    assert handle is not None, "the distill goal was rejected"
    result = _wait_result(handle.get_result_async()).result
    assert result.success and result.skill_dir == "skills/drawer" and result.num_keypoints == 8
    assert [f.stage for f in feedback] == ["load_demos", "propose", "verify", "write"]
    assert feedback[-1].progress == pytest.approx(1.0) and feedback[0].detail == "2 demos"


def test_distill_action_can_be_cancelled(server_process, ros):
    client = ActionClient(ros.node, Distill, "/kalm/distill")
    assert client.wait_for_server(timeout_sec=30.0)
    feedback: list[Distill.Feedback] = []
    handle = client.send_goal_and_wait(Distill.Goal(skill_name="x"), 30.0,
                                       feedback_callback=lambda f: feedback.append(f.feedback))
    assert handle is not None, "the distill goal was rejected"
    assert wait_for(lambda: feedback, timeout=30.0)
    _wait_result(handle.cancel_goal_async())
    outcome = _wait_result(handle.get_result_async())
    assert not outcome.result.success
    assert outcome.result.message.startswith("cancelled during")
    assert len(feedback) < 4
