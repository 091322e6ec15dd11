import numpy as np
import pytest

from kalm_cell.safety import SafetyGuard, SafetySettings
from kalm_msgs_py.trajectory import make_trajectory
from kalm_planner.description import READY_POSE, load_franka


@pytest.fixture(scope="module")
def guard() -> SafetyGuard:
    return SafetyGuard(load_franka())


def _smooth(guard, delta=0.3, points=30, duration=3.0, names=None):
    q = READY_POSE + np.outer(0.5 - 0.5 * np.cos(np.linspace(0, np.pi, points)), np.full(7, delta))
    return make_trajectory(names or guard.joint_names, q, np.linspace(0.1, duration, points))


def _limits(violations):
    return [v.limit for v in violations]


def test_smooth_trajectory_from_the_current_state_passes(guard):
    assert guard.check(_smooth(guard), READY_POSE, joint_state_age=0.01, gripper=np.ones(30)) == []


def test_joint_order_on_the_wire_does_not_matter(guard):
    trajectory = _smooth(guard)
    reversed_names = make_trajectory(trajectory.names[::-1], trajectory.positions[:, ::-1], trajectory.times)
    assert guard.check(reversed_names, READY_POSE, 0.01) == []


def test_too_fast_is_rejected_naming_joint_and_waypoint(guard):
    violations = guard.check(_smooth(guard, delta=0.6, duration=0.3), READY_POSE, 0.01)
    assert "joint velocity" in _limits(violations)
    velocity = next(v for v in violations if v.limit == "joint velocity")
    assert velocity.waypoint > 0 and "fr3_joint" in velocity.detail and "rad/s" in velocity.detail


def test_position_limit_margin(guard):
    trajectory = _smooth(guard)
    q = trajectory.positions.copy()
    q[12, 3] = guard.limits.upper[3] - 0.005  # inside the limit, inside the margin
    violations = guard.check(make_trajectory(trajectory.names, q, trajectory.times), READY_POSE, 0.01)
    first = violations[0]
    assert (first.limit, first.waypoint) == ("joint position", 12) and "fr3_joint4" in first.detail


def test_start_away_from_current_state_and_stale_state(guard):
    violations = guard.check(_smooth(guard), READY_POSE + 0.2, joint_state_age=2.0)
    assert _limits(violations)[:2] == ["stale joint state", "start state"]
    assert _limits(guard.check(_smooth(guard), None, None)) == ["stale joint state"]


def test_table_collision_and_workspace(guard):
    franka = guard.franka
    down = READY_POSE.copy()
    down[1], down[3], down[5] = 1.5, -1.5, 2.5  # shoulder forward, elbow bent, wrist down: through the table
    q = np.linspace(READY_POSE, down, 40)
    assert franka.tool_pose(down)[2, 3] < 0
    violations = guard.check(make_trajectory(guard.joint_names, q, np.linspace(0.1, 8.0, 40)), READY_POSE, 0.01)
    assert {"workspace", "collision"} <= set(_limits(violations))
    collision = next(v for v in violations if v.limit == "collision")
    assert "table" in collision.detail


def test_wrong_joints_and_bad_gripper(guard):
    wrong = _smooth(guard, names=[f"panda_joint{i}" for i in range(1, 8)])
    assert _limits(guard.check(wrong, READY_POSE, 0.01)) == ["joint names"]
    gripper = np.ones(30)
    gripper[7] = 1.5
    [violation] = guard.check(_smooth(guard), READY_POSE, 0.01, gripper=gripper)
    assert (violation.limit, violation.waypoint) == ("gripper", 7)


def test_settings_are_validated():
    with pytest.raises(ValueError, match="velocity_fraction"):
        SafetySettings(velocity_fraction=1.5)


def test_single_point_zero_duration_trajectory_is_refused_by_name(guard):
    single = make_trajectory(guard.joint_names, READY_POSE[None], np.zeros(1))
    violations = guard.check(single, READY_POSE, 0.01)
    assert _limits(violations) == ["trajectory"]
    assert "1 point(s)" in str(violations[0]) and "at least 2" in str(violations[0])
    empty = make_trajectory(guard.joint_names, np.zeros((0, 7)), np.zeros(0))
    assert "0 point(s)" in str(guard.check(empty, READY_POSE, 0.01)[0])


def test_trajectory_ending_at_or_before_time_zero_is_refused(guard):
    trajectory = _smooth(guard, points=2)
    shifted = make_trajectory(trajectory.names, trajectory.positions, trajectory.times - trajectory.times[-1])
    violations = guard.check(shifted, READY_POSE, 0.01)
    assert _limits(violations) == ["trajectory timing", "trajectory duration"]
    assert violations[0].waypoint == 0 and "negative" in violations[0].detail
    assert "ends at time_from_start 0.000 s" in str(violations[1])


def test_two_points_with_positive_duration_pass(guard):
    q = np.array([READY_POSE, READY_POSE + 0.01])
    assert guard.check(make_trajectory(guard.joint_names, q, np.array([0.0, 1.0])), READY_POSE, 0.01) == []
