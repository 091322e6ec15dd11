"""The distill node's execute callback: whatever distillation raises aborts the goal with a message naming it
(a client never reads an empty message)."""

from __future__ import annotations

import pytest

from kalm_msgs.action import Distill
from tests.ros_harness import FakeGoalHandle


@pytest.fixture
def distill_node():
    import rclpy

    from kalm_perception.distill_node import DistillNode

    rclpy.init(args=["kalm_distill_test"])
    node = DistillNode()
    yield node
    node.destroy_node()
    rclpy.shutdown()


@pytest.mark.parametrize(("error", "expected"), [
    (OSError(28, "No space left on device"), "distill error: OSError: [Errno 28] No space left on device"),
    (KeyError("color"), "distill error: KeyError: 'color'"),
    (ValueError(), "ValueError"),  # a user error without words still says what it was
])
def test_an_error_during_distillation_aborts_naming_it(distill_node, monkeypatch, tmp_path, error, expected):
    from kalm_perception import distill_node as module

    def failing(*_args, **_kwargs):
        raise error

    monkeypatch.setattr(module, "distill_skill", failing)
    goal = FakeGoalHandle(Distill.Goal(task="open the drawer", demo_paths=[str(tmp_path / "demo")],
                                 output_dir=str(tmp_path / "skill")))
    result = distill_node._execute(goal)
    assert goal.ended == "aborted" and not result.success
    assert result.message == expected
