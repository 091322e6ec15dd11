"""Time parameterisation of joint paths within velocity and acceleration limits, with toppra.

toppra (TOPP-RA, MIT, pinned in requirements) computes the time-optimal path velocity under joint velocity and
acceleration constraints. ruckig's free edition only does point-to-point motions (waypoints need the paid
edition or its cloud API), so it does not fit a 48-waypoint execution path.

Two path shapes:
- `retime_smooth`: a cubic spline through the waypoints (the execution's 48 IK solutions), started and ended at
  rest; the output has one point per waypoint, so per-waypoint data (the gripper) stays aligned.
- `retime_segments`: each straight segment of a planner path from rest to rest, so the motion follows exactly the
  segments that were collision-checked; sampled every `sample_period` seconds.
Both can also cap the tool's Cartesian speed (`ToolSpeed`, the bridges' `max_tool_speed`): a toppra constraint on
the path velocity from the tool's linear Jacobian, |J(q) dq/ds| ds/dt <= cap, at every grid point.
Jerk is not limited (toppra's constant-acceleration parameterisation); the Franka's controller smooths it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import toppra as ta
from toppra.constraint import LinearConstraint

from kalm_planner.description import JointLimits

ta.setup_logging("WARNING")

# toppra enforces the constraints at its grid points only; this factor keeps the points between them inside.
LIMIT_SAFETY = 0.95


class TimingError(RuntimeError):
    """The path cannot be time-parameterised within the limits."""


@dataclass(frozen=True)
class TimingSettings:
    velocity_scale: float = 0.5  # fraction of the joint velocity limits to use
    acceleration_scale: float = 0.5  # fraction of the joint acceleration limits to use
    sample_period: float = 0.05  # seconds between approach samples
    grid_step: float = 0.02  # path-parameter step (rad of joint-space distance) of toppra's grid
    dwell_time: float = 0.2  # seconds the arm rests where the execution repeats a waypoint
    # rad (joint-space distance): consecutive waypoints closer than this are one held position (a near-repeat in
    # a spline is a cusp where toppra's path velocity drops to zero)
    hold_tolerance: float = 1e-4

    def __post_init__(self) -> None:
        for name in ("velocity_scale", "acceleration_scale"):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"timing {name} must be in (0, 1], got {getattr(self, name)}")
        for name in ("sample_period", "grid_step", "dwell_time", "hold_tolerance"):
            if getattr(self, name) <= 0:
                raise ValueError(f"timing {name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class ToolSpeed:
    """A cap on the tool frame's speed: `jacobian(q)` is its (3, 7) linear Jacobian, `max_speed` in m/s."""

    jacobian: Callable[[np.ndarray], np.ndarray]
    max_speed: float

    def __post_init__(self) -> None:
        if not self.max_speed > 0:
            raise ValueError(f"tool max_speed must be > 0, got {self.max_speed}")


class ToolSpeedConstraint(LinearConstraint):
    """toppra constraint: tool speed |J(q(s)) q'(s)| * s_dot <= cap, i.e. s_dot^2 <= (cap / |J q'|)^2.

    toppra bounds s_dot at its grid points only. Between two of them its constant path acceleration makes s_dot^2
    linear in s, so s_dot stays below the larger of its two ends; each grid point's bound therefore uses the
    largest |J q'| sampled (at most `sample_step` of path apart) over both intervals beside it, which keeps the
    cap between grid points too (up to the sampling, which LIMIT_SAFETY covers).
    """

    def __init__(self, tool: ToolSpeed, dof: int, cap: float, sample_step: float):
        super().__init__()
        self.tool, self.dof, self.cap, self.sample_step = tool, dof, cap, sample_step
        self._format_string = f"    Tool speed limit: {cap} m/s\n"

    def compute_constraint_params(self, path, gridpoints):
        gridpoints = np.asarray(gridpoints, dtype=float)
        per_interval = max(2, int(np.ceil(np.diff(gridpoints).max() / self.sample_step)) + 1)
        fractions = np.linspace(0.0, 1.0, per_interval)
        samples = (gridpoints[:-1, None] + np.diff(gridpoints)[:, None] * fractions[None, :]).ravel()
        positions, tangents = path(samples), path(samples, 1)
        jacobians = np.array([self.tool.jacobian(q) for q in positions])
        per_unit = np.linalg.norm(np.einsum("nij,nj->ni", jacobians, tangents), axis=1)
        largest_in = per_unit.reshape(len(gridpoints) - 1, per_interval).max(axis=1)
        per_point = np.maximum(np.r_[largest_in, largest_in[-1]], np.r_[largest_in[0], largest_in])
        largest = np.full(len(gridpoints), 1e16)  # toppra's own stand-in for "unbounded"
        moving = per_point > 1e-9
        largest[moving] = np.minimum((self.cap / per_point[moving]) ** 2, 1e16)
        return None, None, None, None, None, None, np.stack([np.zeros(len(gridpoints)), largest], axis=1)


@dataclass(frozen=True)
class TimedPath:
    positions: np.ndarray  # (T, 7)
    velocities: np.ndarray  # (T, 7)
    accelerations: np.ndarray  # (T, 7)
    times: np.ndarray  # (T,) seconds from start, strictly increasing

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def then(self, other: TimedPath) -> TimedPath:
        """This path followed by `other` (whose first point repeats this one's last, at rest)."""
        offset = self.times[-1] + other.times[1:]
        return TimedPath(np.vstack([self.positions, other.positions[1:]]),
                         np.vstack([self.velocities, other.velocities[1:]]),
                         np.vstack([self.accelerations, other.accelerations[1:]]),
                         np.concatenate([self.times, offset]))


def at_rest(q: np.ndarray) -> TimedPath:
    q = np.asarray(q, dtype=float).reshape(1, -1)
    return TimedPath(q.copy(), np.zeros_like(q), np.zeros_like(q), np.zeros(1))


_CONSTRAINTS: dict[tuple, list] = {}


def _constraints(limits: JointLimits, settings: TimingSettings) -> list:
    """toppra's joint velocity/acceleration constraints, built once per limits and scales (toppra formats its
    limit arrays into a message on every construction, which costs milliseconds)."""
    velocity = limits.velocity * settings.velocity_scale * LIMIT_SAFETY
    acceleration = limits.acceleration * settings.acceleration_scale * LIMIT_SAFETY
    key = (tuple(velocity), tuple(acceleration))
    if key not in _CONSTRAINTS:
        _CONSTRAINTS[key] = [
            ta.constraint.JointVelocityConstraint(np.stack([-velocity, velocity], 1)),
            ta.constraint.JointAccelerationConstraint(np.stack([-acceleration, acceleration], 1))]
    return _CONSTRAINTS[key]


def _parameterise(path: ta.SplineInterpolator, knots: np.ndarray, limits: JointLimits,
                  settings: TimingSettings, grid_points: int | None = None, tool: ToolSpeed | None = None
                  ) -> tuple[np.ndarray, ta.parametrizer.ParametrizeConstAccel]:
    """Times of the path parameters `knots` and the time-parameterised trajectory (toppra's grid: one point
    per `grid_step`, or `grid_points` uniform points)."""
    length = float(knots[-1])
    # at least one point between the ends: rest to rest over two grid points has zero path velocity throughout
    count = grid_points or max(3, int(np.ceil(length / settings.grid_step)) + 1)
    uniform = np.linspace(0.0, length, count)
    # knots plus the uniform points not crowding a knot (near-coincident grid points make toppra stall)
    distance_to_knot = np.abs(uniform[:, None] - knots[None, :]).min(axis=1)
    crowding = min(settings.grid_step, length / (count - 1)) / 4
    grid = np.unique(np.concatenate([uniform[distance_to_knot > crowding], knots]))
    constraints = _constraints(limits, settings)
    if tool is not None:
        constraints = [*constraints, ToolSpeedConstraint(tool, len(limits.velocity), tool.max_speed * LIMIT_SAFETY,
                                                         2 * settings.grid_step)]
    algorithm = ta.algorithm.TOPPRA(constraints, path, gridpoints=grid, parametrizer="ParametrizeConstAccel")
    _, path_velocity, _ = algorithm.compute_parameterization(0.0, 0.0)
    if path_velocity is None or not np.all(np.isfinite(path_velocity)):
        raise TimingError("toppra found no parameterisation within the velocity/acceleration limits")
    path_velocity = np.maximum(path_velocity, 0.0)
    if np.any(path_velocity[1:-1] <= 0.0):
        raise TimingError(f"toppra's path velocity drops to zero inside the path (at s = "
                          f"{grid[1:-1][np.argmax(path_velocity[1:-1] <= 0.0)]:.4f} of {length:.4f}): a cusp")
    # Constant path acceleration between grid points (toppra's ParametrizeConstAccel): dt = 2 ds / (v_i + v_i+1).
    times = np.concatenate([[0.0], np.cumsum(2.0 * np.diff(grid) / (path_velocity[:-1] + path_velocity[1:]))])
    trajectory = ta.parametrizer.ParametrizeConstAccel(path, grid, path_velocity)
    return times[np.searchsorted(grid, knots)], trajectory


def _evaluate(trajectory: ta.parametrizer.ParametrizeConstAccel, times: np.ndarray) -> tuple[np.ndarray, ...]:
    return trajectory(times, 0), trajectory(times, 1), trajectory(times, 2)


def retime_smooth(waypoints: np.ndarray, limits: JointLimits, settings: TimingSettings | None = None,
                  tool: ToolSpeed | None = None) -> TimedPath:
    """Rest-to-rest cubic spline through every waypoint; one output point per waypoint.

    Where a waypoint repeats the previous one within `hold_tolerance` (the arm holds while the gripper acts), the
    arm comes to rest there and the next stretch starts `dwell_time` later.
    """
    settings = settings or TimingSettings()
    waypoints = np.asarray(waypoints, dtype=float)
    steps = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    breaks = np.flatnonzero(steps < settings.hold_tolerance) + 1
    timed: TimedPath | None = None
    for stretch in np.split(waypoints, breaks):
        part = _retime_stretch(stretch, limits, settings, tool)
        if timed is None:
            timed = part
        else:
            timed = TimedPath(np.vstack([timed.positions, part.positions]),
                              np.vstack([timed.velocities, part.velocities]),
                              np.vstack([timed.accelerations, part.accelerations]),
                              np.concatenate([timed.times, timed.times[-1] + settings.dwell_time + part.times]))
    assert timed is not None
    return _validated(timed, limits, settings)


def _retime_stretch(waypoints: np.ndarray, limits: JointLimits, settings: TimingSettings,
                    tool: ToolSpeed | None) -> TimedPath:
    """Rest-to-rest spline through distinct consecutive waypoints."""
    if len(waypoints) == 1:
        return at_rest(waypoints[0])
    knots = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1))])
    # not-a-knot ends: a clamped (zero-slope) end is a singular point where toppra stalls to a crawl
    path = ta.SplineInterpolator(knots, waypoints, bc_type="not-a-knot")
    knot_times, trajectory = _parameterise(path, knots, limits, settings, tool=tool)
    positions, velocities, accelerations = _evaluate(trajectory, knot_times)
    positions[:] = waypoints  # exact, not the spline's rounding
    velocities[[0, -1]] = 0.0
    return TimedPath(positions, velocities, accelerations, knot_times)


def retime_segments(waypoints: np.ndarray, limits: JointLimits, settings: TimingSettings | None = None,
                    tool: ToolSpeed | None = None) -> TimedPath:
    """Each straight segment from rest to rest, sampled every `sample_period` seconds (and at its ends)."""
    settings = settings or TimingSettings()
    waypoints = np.asarray(waypoints, dtype=float)
    timed = at_rest(waypoints[0])
    for a, b in zip(waypoints[:-1], waypoints[1:], strict=True):
        length = float(np.linalg.norm(b - a))
        if length < 1e-9:
            continue
        # two knots with natural end conditions: the straight line a -> b at constant dq/ds
        path = ta.SplineInterpolator([0.0, length], np.stack([a, b]), bc_type="natural")
        # dq/ds is constant on a line, so the joint constraints do not vary along it and a coarse grid is exact;
        # the tool's speed per unit of path varies with the Jacobian: with a tool cap, a grid point per 0.1 rad
        # (the constraint samples between them)
        points = 8 if tool is None else max(8, int(np.ceil(length / 0.1)) + 1)
        knot_times, trajectory = _parameterise(path, np.array([0.0, length]), limits, settings, points, tool)
        duration = float(knot_times[-1])
        count = max(2, int(np.ceil(duration / settings.sample_period)) + 1)
        times = np.linspace(0.0, duration, count)
        positions, velocities, accelerations = _evaluate(trajectory, times)
        positions[0], positions[-1] = a, b
        velocities[[0, -1]] = 0.0
        timed = timed.then(TimedPath(positions, velocities, accelerations, times))
    return _validated(timed, limits, settings)


def _validated(timed: TimedPath, limits: JointLimits, settings: TimingSettings) -> TimedPath:
    problem = limit_violation(timed, limits, settings.velocity_scale, settings.acceleration_scale)
    if problem:
        raise TimingError(problem)
    return timed


def limit_violation(timed: TimedPath, limits: JointLimits, velocity_scale: float = 1.0,
                    acceleration_scale: float = 1.0, tolerance: float = 1e-6) -> str:
    """'' when positions, velocities, accelerations and point-to-point mean velocities are within limits;
    otherwise a message naming the joint, the point and the value."""
    positions, times = timed.positions, timed.times
    arrays = (positions, times, timed.velocities, timed.accelerations)
    if not all(np.all(np.isfinite(values)) for values in arrays):
        return "trajectory contains NaN or inf"
    if len(times) > 1 and np.any(np.diff(times) <= 0):
        return "trajectory times do not strictly increase"
    low = np.argwhere(positions < limits.lower - tolerance)
    high = np.argwhere(positions > limits.upper + tolerance)
    for point, joint in list(low[:1]) + list(high[:1]):
        return (f"joint{joint + 1} position {positions[point, joint]:.4f} rad at point {point} is outside "
                f"[{limits.lower[joint]:.4f}, {limits.upper[joint]:.4f}]")
    velocity_limit = limits.velocity * velocity_scale + tolerance
    acceleration_limit = limits.acceleration * acceleration_scale + tolerance
    checks = [("velocity", np.abs(timed.velocities), velocity_limit),
              ("acceleration", np.abs(timed.accelerations), acceleration_limit)]
    if len(times) > 1:
        mean_velocity = np.abs(np.diff(positions, axis=0)) / np.diff(times)[:, None]
        checks.append(("mean velocity between points", mean_velocity, velocity_limit))
    for label, values, limit in checks:
        over = np.argwhere(values > limit)
        if len(over):
            point, joint = over[0]
            return (f"joint{joint + 1} {label} {values[point, joint]:.3f} at point {point} exceeds the limit "
                    f"{limit[joint]:.3f}")
    return ""
