"""The one definition of the bridges' limits (kalm_planner.safety): bounds, and the guard on plain arrays."""

from __future__ import annotations

import numpy as np

from kalm_planner.description import FR3_LIMITS, READY_POSE
from kalm_planner.safety import SafetyGuard, SafetySettings


def test_bounds_are_the_published_limits_less_the_margin_and_fractions():
    settings = SafetySettings()
    lower, upper = settings.position_bounds(FR3_LIMITS)
    np.testing.assert_allclose(lower, FR3_LIMITS.lower + 0.01)
    np.testing.assert_allclose(upper, FR3_LIMITS.upper - 0.01)
    np.testing.assert_allclose(settings.velocity_limits(FR3_LIMITS), 0.9 * FR3_LIMITS.velocity)
    np.testing.assert_allclose(settings.acceleration_limits(FR3_LIMITS), FR3_LIMITS.acceleration)


def test_the_guard_on_arrays_refuses_non_finite_or_unordered_times(franka):
    guard = SafetyGuard(franka)
    q = np.linspace(READY_POSE, READY_POSE + 0.05, 4)
    assert guard.check_positions(q, np.array([0.0, 0.5, 1.0, 1.5]), READY_POSE, 0.0) == []
    [bad] = guard.check_positions(q, np.array([0.0, 0.5, 1.0, np.inf]), READY_POSE, 0.0)
    assert (bad.limit, str(bad)) == ("trajectory", "trajectory: positions or times contain NaN or inf")
    [unordered] = guard.check_positions(q, np.array([0.0, 0.5, 0.5, 1.0]), READY_POSE, 0.0)
    assert (unordered.limit, unordered.waypoint) == ("trajectory timing", 2)
