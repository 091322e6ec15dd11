"""The one definition of what a bridge may execute: the limits, and the checks of a trajectory against them.

Every bridge (simulated or real) runs `SafetyGuard` before anything moves (through `kalm_cell.safety`), and the
planner runs the same guard on every trajectory it would return, so a trajectory the planner calls feasible is one
the bridges accept. The planner's time parameterisation and collision checks also read their limits from
`SafetySettings` (joint position margin, velocity and acceleration fractions, tool speed cap, workspace box, boxes).

A trajectory is rejected, with every violation named by its limit and waypoint, unless: its joints are exactly
the 7 arm joints; it has at least 2 points, no negative time and a duration > 0; it starts at the current joint
state; every waypoint is inside the position limits less a margin; finite-difference joint velocities and
accelerations are inside the (scaled) published limits; the tool stays inside the workspace box and under a speed
cap; the densely interpolated path is free of self-collision and table collision; the joint state it starts from
is fresh (watchdog); gripper values are in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kalm_msgs_py.trajectory import JointTrajectoryData
from kalm_planner.collision import Box, CollisionWorld
from kalm_planner.description import FrankaModel, JointLimits
from kalm_planner.workspace import Workspace

__all__ = ["TABLE_CENTER", "TABLE_SIZE", "SafetyGuard", "SafetySettings", "Violation", "default_table"]

TABLE_CENTER = (0.45, 0.0, -0.02)  # the sim cell's table (kalm_cell.sim.scene): 1.3 x 1.6 m, top at z = 0
TABLE_SIZE = (1.3, 1.6, 0.04)


def default_table() -> Box:
    """The table the robot stands on: top face at z = 0 of the base frame."""
    return Box("table", center=np.array(TABLE_CENTER), size=np.array(TABLE_SIZE), support=True)


@dataclass(frozen=True)
class SafetySettings:
    position_margin: float = 0.01  # rad kept inside every position limit
    velocity_fraction: float = 0.9  # of the published joint velocity limit
    acceleration_fraction: float = 1.0  # of the published limit (finite differences overestimate slightly)
    max_tool_speed: float = 1.0  # m/s of the tool frame (Franka allows 1.7 m/s; a cell should be slower)
    start_tolerance: float = 0.05  # rad between the first waypoint and the current joint state
    max_joint_state_age: float = 0.5  # s: older joint states are stale (watchdog)
    collision_step: float = 0.02  # rad per joint between dense collision checks
    workspace: Workspace = field(default_factory=Workspace)
    boxes: tuple[Box, ...] = field(default_factory=lambda: (default_table(),))

    def __post_init__(self) -> None:
        for name in ("velocity_fraction", "acceleration_fraction"):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"safety setting {name} must be in (0, 1], got {getattr(self, name)}")
        for name in ("position_margin", "max_tool_speed", "start_tolerance", "max_joint_state_age",
                     "collision_step"):
            if getattr(self, name) < 0 or (name != "position_margin" and getattr(self, name) == 0):
                raise ValueError(f"safety setting {name} must be > 0, got {getattr(self, name)}")

    def position_bounds(self, limits: JointLimits) -> tuple[np.ndarray, np.ndarray]:
        """The joint positions a trajectory may visit: the limits less `position_margin`."""
        return limits.lower + self.position_margin, limits.upper - self.position_margin

    def velocity_limits(self, limits: JointLimits) -> np.ndarray:
        return self.velocity_fraction * limits.velocity

    def acceleration_limits(self, limits: JointLimits) -> np.ndarray:
        return self.acceleration_fraction * limits.acceleration


@dataclass(frozen=True)
class Violation:
    limit: str  # which check failed, e.g. "joint velocity"
    waypoint: int  # index of the first offending waypoint, -1 when not tied to one
    detail: str

    def __str__(self) -> str:
        where = f" at waypoint {self.waypoint}" if self.waypoint >= 0 else ""
        return f"{self.limit}{where}: {self.detail}"


class SafetyGuard:
    """Checks trajectories for one Franka. Not thread-safe (one collision world): one guard per thread."""

    def __init__(self, franka: FrankaModel, settings: SafetySettings | None = None):
        self.franka = franka
        self.settings = settings or SafetySettings()
        self.limits = franka.description.limits
        self.joint_names = franka.description.joint_names
        self.world = CollisionWorld(franka, boxes=self.settings.boxes)

    def check(self, trajectory: JointTrajectoryData, current_q: np.ndarray | None, joint_state_age: float | None,
              gripper: np.ndarray | None = None) -> list[Violation]:
        """All violations (empty list = safe to execute). current_q: arm positions in trajectory-name order
        of `self.joint_names` (URDF order); joint_state_age: seconds since that state was received."""
        order = self._urdf_order(trajectory)
        if isinstance(order, Violation):
            return [order]
        q = np.asarray(trajectory.positions, dtype=float)[:, order]
        return self.check_positions(q, np.asarray(trajectory.times, dtype=float), current_q, joint_state_age,
                                    gripper)

    def check_positions(self, q: np.ndarray, times: np.ndarray, current_q: np.ndarray | None,
                        joint_state_age: float | None, gripper: np.ndarray | None = None) -> list[Violation]:
        """`check` of positions (T, 7) already in URDF joint order, with their times (T,). (A trajectory message
        with NaN or inf is refused when it is decoded, before `check`; arrays are checked here.)"""
        q, times = np.asarray(q, dtype=float), np.asarray(times, dtype=float)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(times))):
            return [Violation("trajectory", -1, "positions or times contain NaN or inf")]
        if len(times) > 1 and np.any(np.diff(times) <= 0):
            return [Violation("trajectory timing", int(np.argmax(np.diff(times) <= 0)) + 1,
                              "times must strictly increase")]
        timing = self._check_timing(times)
        if timing:  # velocities and progress are undefined without a start, an end and time between them
            return timing
        violations = self._check_state(q, current_q, joint_state_age)
        violations += self._check_positions(q)
        violations += self._check_dynamics(q, times)
        violations += self._check_tool(q, times)
        violations += self._check_gripper(gripper, len(q))
        if not any(v.limit == "joint position" for v in violations):  # collision model is undefined beyond limits
            violations += self._check_collision(q)
        return violations

    def _urdf_order(self, trajectory: JointTrajectoryData) -> list[int] | Violation:
        names = list(trajectory.names)
        if sorted(names) != sorted(self.joint_names):
            return Violation("joint names", -1, f"trajectory joints {names} are not the arm joints "
                                                f"{list(self.joint_names)}")
        return [names.index(name) for name in self.joint_names]

    @staticmethod
    def _check_timing(times: np.ndarray) -> list[Violation]:
        """At least a start and an end point, no negative time, a duration > 0 (times strictly increase already:
        JointTrajectoryData)."""
        if len(times) < 2:
            return [Violation("trajectory", -1, f"has {len(times)} point(s): at least 2 (a start and an end) "
                                                "are needed")]
        found = []
        if times[0] < 0:
            found.append(Violation("trajectory timing", 0, f"time_from_start {times[0]:.3f} s is negative"))
        if times[-1] <= 0:
            found.append(Violation("trajectory duration", -1, f"ends at time_from_start {times[-1]:.3f} s: "
                                                              "the duration must be > 0"))
        return found

    def _check_state(self, q: np.ndarray, current_q: np.ndarray | None, age: float | None) -> list[Violation]:
        if current_q is None or age is None:
            return [Violation("stale joint state", -1, "no joint state received yet")]
        found = []
        if age > self.settings.max_joint_state_age:
            found.append(Violation("stale joint state", -1, f"last joint state is {age:.2f} s old "
                                                            f"(> {self.settings.max_joint_state_age} s)"))
        deviation = np.abs(q[0] - np.asarray(current_q, dtype=float))
        if deviation.max() > self.settings.start_tolerance:
            joint = int(np.argmax(deviation))
            found.append(Violation("start state", 0, f"{self.joint_names[joint]} starts {deviation[joint]:.3f} rad "
                                                     f"from the current state (> {self.settings.start_tolerance})"))
        return found

    def _check_positions(self, q: np.ndarray) -> list[Violation]:
        margin = self.settings.position_margin
        lower, upper = self.settings.position_bounds(self.limits)
        below, above = q < lower, q > upper
        bad = below | above
        if not bad.any():
            return []
        waypoint, joint = map(int, np.argwhere(bad)[0])
        bound = lower[joint] if below[waypoint, joint] else upper[joint]
        return [Violation("joint position", waypoint, f"{self.joint_names[joint]} = {q[waypoint, joint]:.4f} rad "
                                                      f"beyond {bound:.4f} (limit with {margin} rad margin)")]

    def _check_dynamics(self, q: np.ndarray, times: np.ndarray) -> list[Violation]:
        if len(q) < 2:
            return []
        dt = np.diff(times)[:, None]
        velocity = np.diff(q, axis=0) / dt
        found = self._first_over("joint velocity", np.abs(velocity), self.settings.velocity_limits(self.limits),
                                 "rad/s", offset=1)
        if len(q) >= 3:
            mid_dt = (times[2:] - times[:-2])[:, None] / 2
            acceleration = np.diff(velocity, axis=0) / mid_dt
            found += self._first_over("joint acceleration", np.abs(acceleration),
                                      self.settings.acceleration_limits(self.limits), "rad/s^2", offset=1)
        return found

    def _first_over(self, limit: str, values: np.ndarray, bound: np.ndarray, unit: str, offset: int
                    ) -> list[Violation]:
        over = values > bound
        if not over.any():
            return []
        row, joint = map(int, np.argwhere(over)[0])
        return [Violation(limit, row + offset, f"{self.joint_names[joint]} {values[row, joint]:.3f} {unit} "
                                               f"> {bound[joint]:.3f}")]

    def _check_tool(self, q: np.ndarray, times: np.ndarray) -> list[Violation]:
        positions = self.franka.tool_positions(q)
        found = []
        outside = self.settings.workspace.first_outside(positions)
        if outside >= 0:
            found.append(Violation("workspace", outside, f"tool at {np.round(positions[outside], 3).tolist()} "
                                                         f"outside {self.settings.workspace.lower}.."
                                                         f"{self.settings.workspace.upper}"))
        if len(q) >= 2:
            speed = np.linalg.norm(np.diff(positions, axis=0), axis=1) / np.diff(times)
            if speed.max() > self.settings.max_tool_speed:
                index = int(np.argmax(speed > self.settings.max_tool_speed))
                found.append(Violation("tool speed", index + 1, f"{speed[index]:.3f} m/s > "
                                                                f"{self.settings.max_tool_speed} m/s"))
        return found

    def _check_gripper(self, gripper: np.ndarray | None, points: int) -> list[Violation]:
        if gripper is None or len(gripper) == 0:
            return []
        gripper = np.asarray(gripper, dtype=float)
        if gripper.shape != (points,):
            return [Violation("gripper", -1, f"{gripper.size} gripper values for {points} trajectory points")]
        bad = ~np.isfinite(gripper) | (gripper < 0) | (gripper > 1)
        if bad.any():
            index = int(np.argmax(bad))
            return [Violation("gripper", index, f"opening {gripper[index]} is outside [0, 1]")]
        return []

    def _check_collision(self, q: np.ndarray) -> list[Violation]:
        hit = self.world.first_invalid(q, max_step=self.settings.collision_step)
        if hit is None:
            return []
        segment, q_hit = hit
        return [Violation("collision", segment, f"{self.world.describe(q_hit)} (between waypoints {segment} and "
                                                f"{min(segment + 1, len(q) - 1)})")]
