"""The /kalm/distill action keeps an existing skill: a goal for a folder that holds one is aborted naming the file
and the node parameter that allows replacing it (Distill goals have no overwrite field)."""

from __future__ import annotations

import numpy as np
import pytest

from kalm_msgs.action import Distill
from tests.kalm_perception.test_node import start, stop
from tests.ros_harness import wait_for

pytestmark = pytest.mark.graph


def test_a_distill_goal_for_an_existing_skill_is_aborted_unless_the_node_allows_it(ros, tmp_path):
    from action_msgs.msg import GoalStatus
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    skill = tmp_path / "skills" / "drawer"
    skill.mkdir(parents=True)
    np.savez(skill / "keypoints.npz", positions=np.ones((2, 3)))
    before = (skill / "keypoints.npz").read_bytes()
    process = start("kalm_perception.distill_node")
    try:
        client = ros.action_client(Distill, "/kalm/distill")
        assert client.wait_for_server(timeout_sec=30)
        goal = Distill.Goal(task="open the drawer", demo_paths=[str(tmp_path / "no_such_bag")], skill_name="drawer",
                            output_dir=str(skill))

        def outcome():
            handle = client.send_goal_and_wait(goal, 30)
            assert handle is not None, "the distill goal was rejected"
            future = handle.get_result_async()
            assert wait_for(future.done, 60)
            return future.result()

        refused = outcome()
        assert refused.status == GoalStatus.STATUS_ABORTED and not refused.result.success
        assert refused.result.message == (f"{skill / 'keypoints.npz'} already exists: set /kalm_distill's parameter "
                                          "'overwrite' to true to replace it")
        assert (skill / "keypoints.npz").read_bytes() == before
        allow = Parameter(name="overwrite", value=ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=True))
        answer = ros.call(SetParameters, "/kalm_distill/set_parameters", SetParameters.Request(parameters=[allow]))
        assert answer.results[0].successful, answer.results[0].reason
        allowed = outcome()  # past the check: now the missing bag is what stops it
        assert allowed.status == GoalStatus.STATUS_ABORTED and "already exists" not in allowed.result.message
        assert "no_such_bag" in allowed.result.message
    finally:
        stop(process)
