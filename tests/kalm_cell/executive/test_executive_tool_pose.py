"""The executive's tool position for the closed loop's contact test: a pose in base_frame or the configured
coincident frame counts; one in another frame, or older than TOOL_POSE_AGE, gives none (the execution is then not
watched)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped


@pytest.fixture
def executive():
    import rclpy

    from kalm_cell.executive.node import ExecutiveNode

    rclpy.init(args=["kalm_executive_test", "--ros-args", "-p", "watch_object:=true",
                     "-p", "tool_pose_frame:=fr3_link0"])
    node = ExecutiveNode()
    yield node
    node.destroy_node()
    rclpy.shutdown()


def pose(frame: str, x: float) -> PoseStamped:
    msg = PoseStamped()
    msg.header.frame_id = frame
    msg.pose.position.x, msg.pose.position.z = x, 0.3
    return msg


def test_the_tool_pose_counts_in_the_base_frame_or_the_coincident_one_only(executive):
    assert executive.tool_position() is None  # none received yet
    executive._on_tool_pose(pose("base", 0.4))
    assert np.allclose(executive.tool_position(), [0.4, 0.0, 0.3])
    executive._on_tool_pose(pose("fr3_link0", 0.5))
    assert np.allclose(executive.tool_position(), [0.5, 0.0, 0.3])
    executive._on_tool_pose(pose("world", 0.9))  # not comparable with the keypoints: ignored (and warned once)
    assert np.allclose(executive.tool_position(), [0.5, 0.0, 0.3])


def test_a_stale_tool_pose_says_nothing(executive):
    from kalm_cell.executive.node import TOOL_POSE_AGE

    executive._on_tool_pose(pose("base", 0.4))
    executive._tool = (time.monotonic() - TOOL_POSE_AGE - 0.1, executive._tool[1])
    assert executive.tool_position() is None
