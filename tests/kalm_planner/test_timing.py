"""toppra time parameterisation: within velocity/acceleration limits, through every waypoint, at rest at ends."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicHermiteSpline

from kalm_planner.description import FR3_LIMITS, PANDA_LIMITS, READY_POSE
from kalm_planner.timing import TimedPath, TimingSettings, limit_violation, retime_segments, retime_smooth


def _assert_within_limits(timed: TimedPath, limits, settings: TimingSettings) -> None:
    assert limit_violation(timed, limits, settings.velocity_scale, settings.acceleration_scale) == ""
    # what a controller interpolating the points (cubic Hermite on positions + velocities) would command
    spline = CubicHermiteSpline(timed.times, timed.positions, timed.velocities)
    fine = np.linspace(0.0, timed.duration, 4000)
    assert np.all(np.abs(spline(fine, 1)) <= limits.velocity * settings.velocity_scale * 1.02)


@pytest.mark.parametrize("limits", [FR3_LIMITS, PANDA_LIMITS], ids=["fr3", "panda"])
def test_smooth_execution_respects_limits_and_keeps_every_waypoint(limits):
    rng = np.random.default_rng(1)
    waypoints = READY_POSE + np.cumsum(rng.normal(0.0, 0.04, size=(48, 7)), axis=0)
    settings = TimingSettings(velocity_scale=0.8, acceleration_scale=0.8)
    timed = retime_smooth(waypoints, limits, settings)
    assert len(timed.times) == 48 and timed.times[0] == 0.0 and np.all(np.diff(timed.times) > 0)
    np.testing.assert_allclose(timed.positions, waypoints)
    np.testing.assert_allclose(timed.velocities[[0, -1]], 0.0)
    _assert_within_limits(timed, limits, settings)


def test_faster_limits_give_a_shorter_trajectory():
    waypoints = np.linspace(READY_POSE, READY_POSE + 0.8, 48)
    slow = retime_smooth(waypoints, FR3_LIMITS, TimingSettings(velocity_scale=0.2, acceleration_scale=0.2))
    fast = retime_smooth(waypoints, FR3_LIMITS, TimingSettings(velocity_scale=1.0, acceleration_scale=1.0))
    assert fast.duration < 0.6 * slow.duration


def test_repeated_waypoint_makes_the_arm_dwell():
    waypoints = np.linspace(READY_POSE, READY_POSE + 0.3, 10)
    waypoints = np.insert(waypoints, 5, waypoints[4], axis=0)  # the arm holds while the gripper acts
    settings = TimingSettings(dwell_time=0.25)
    timed = retime_smooth(waypoints, FR3_LIMITS, settings)
    assert len(timed.times) == 11
    assert timed.times[5] - timed.times[4] == pytest.approx(0.25)
    np.testing.assert_allclose(timed.velocities[[4, 5]], 0.0)
    _assert_within_limits(timed, FR3_LIMITS, settings)


def test_segments_follow_the_straight_planner_path_from_rest_to_rest():
    corner = READY_POSE + np.array([0.5, -0.3, 0.2, 0.3, -0.4, 0.2, 0.6])
    waypoints = np.stack([READY_POSE, corner, READY_POSE - 0.2])
    settings = TimingSettings(sample_period=0.02)
    timed = retime_segments(waypoints, FR3_LIMITS, settings)
    _assert_within_limits(timed, FR3_LIMITS, settings)
    corner_index = int(np.argmin(np.linalg.norm(timed.positions - corner, axis=1)))
    np.testing.assert_allclose(timed.positions[corner_index], corner, atol=1e-9)
    np.testing.assert_allclose(timed.velocities[corner_index], 0.0, atol=1e-9)
    # every sample of the first segment lies on the straight line READY_POSE -> corner
    first = timed.positions[:corner_index + 1] - READY_POSE
    direction = (corner - READY_POSE) / np.linalg.norm(corner - READY_POSE)
    residual = first - np.outer(first @ direction, direction)
    assert np.abs(residual).max() < 1e-9
    assert np.diff(timed.times).max() <= 0.02 + 1e-9


def test_single_configuration_is_a_trajectory_at_rest():
    timed = retime_segments(np.stack([READY_POSE, READY_POSE]), FR3_LIMITS)
    assert len(timed.times) == 1 and timed.duration == 0.0


def test_limit_violation_names_joint_point_and_value():
    positions = np.stack([READY_POSE, READY_POSE + [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]])
    timed = TimedPath(positions, np.zeros_like(positions), np.zeros_like(positions), np.array([0.0, 0.1]))
    message = limit_violation(timed, FR3_LIMITS)
    assert message.startswith("joint3 mean velocity between points 10.000 at point 0 exceeds the limit 2.620")
    outside = TimedPath(np.array([[3.0, 0, 0, -1.0, 0, 1.0, 0]]), np.zeros((1, 7)), np.zeros((1, 7)), np.zeros(1))
    assert "joint1 position 3.0000 rad at point 0 is outside [-2.7437, 2.7437]" in limit_violation(outside, FR3_LIMITS)


def test_tool_speed_cap_holds_on_both_path_shapes(franka):
    from kalm_planner.timing import ToolSpeed

    data = franka.model.createData()
    tool = ToolSpeed(lambda q: franka.tool_linear_jacobian(q, data), max_speed=0.2)
    settings = TimingSettings(sample_period=0.01)
    swing = READY_POSE + np.r_[1.2, 0.3, 0.0, 0.4, 0.0, -0.3, 0.0]

    def top_speed(timed):
        positions = franka.tool_positions(timed.positions)
        return (np.linalg.norm(np.diff(positions, axis=0), axis=1) / np.diff(timed.times)).max()

    for retime, waypoints in ((retime_segments, np.stack([READY_POSE, swing, READY_POSE])),
                              (retime_smooth, np.linspace(READY_POSE, swing, 48))):
        free, capped = retime(waypoints, FR3_LIMITS, settings), retime(waypoints, FR3_LIMITS, settings, tool)
        assert top_speed(free) > 0.35
        assert top_speed(capped) <= 0.2 and capped.duration > free.duration
        assert limit_violation(capped, FR3_LIMITS, settings.velocity_scale, settings.acceleration_scale) == ""
    with pytest.raises(ValueError, match="tool max_speed must be > 0"):
        ToolSpeed(lambda q: np.zeros((3, 7)), 0.0)


def test_near_repeats_and_short_stretches_give_finite_times():
    """A recorded hold is rarely an exact repeat: waypoints 1e-7 rad apart are one held position; a stretch
    shorter than the grid step between two holds, and a tiny straight segment, still get finite times."""
    step = np.full(7, 0.003)
    waypoints = np.stack([READY_POSE, READY_POSE + step, READY_POSE + step + 1e-7, READY_POSE + 2 * step,
                          READY_POSE + 2 * step + 1e-8, READY_POSE + 3 * step])
    timed = retime_smooth(waypoints, FR3_LIMITS)
    assert np.all(np.isfinite(timed.times)) and np.all(np.diff(timed.times) > 0)
    assert limit_violation(timed, FR3_LIMITS) == ""
    tiny = retime_segments(np.stack([READY_POSE, READY_POSE + 1e-6, READY_POSE + 0.2]), FR3_LIMITS)
    assert np.all(np.isfinite(tiny.times)) and limit_violation(tiny, FR3_LIMITS) == ""


def test_limit_violation_refuses_non_finite_trajectories():
    timed = retime_smooth(np.linspace(READY_POSE, READY_POSE + 0.2, 5), FR3_LIMITS)
    broken = TimedPath(timed.positions, timed.velocities, timed.accelerations, np.r_[timed.times[:-1], np.inf])
    assert limit_violation(broken, FR3_LIMITS) == "trajectory contains NaN or inf"
