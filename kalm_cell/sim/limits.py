"""What the sim cell accepts to execute: a trajectory that passes the shared safety layer.

The simulated arm re-checks every trajectory with `kalm_cell.safety.SafetyGuard`, the same checks the real
Franka bridge applies (joint names, at least 2 points and a duration > 0, start state, position / velocity /
acceleration limits, workspace, tool speed, self- and table collision, gripper range), so a trajectory that the
sim executes is one the real cell would accept. A rejection is a `TrajectoryRejected` whose message names every
violated limit and its waypoint; nothing moves.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from kalm_cell.safety import SafetyGuard, SafetySettings
from kalm_msgs_py import MessageFormatError
from kalm_msgs_py.trajectory import JointTrajectoryData
from kalm_planner.description import FrankaDescription, load_franka


class TrajectoryRejected(ValueError):
    """A trajectory the cell refuses to execute; the message says which limit and waypoint."""


@dataclass(frozen=True)
class CheckedTrajectory:
    """An accepted trajectory in URDF joint order (panda_joint1..7)."""

    positions: np.ndarray  # (N, 7) rad
    times: np.ndarray  # (N,) s from the start of execution
    gripper: np.ndarray | None  # (N,) opening in [0, 1]; None = hold the current opening


class TrajectoryChecker:
    """SafetyGuard for the cell's robot description. Not thread-safe: use it from the stepping thread."""

    def __init__(self, description: FrankaDescription, settings: SafetySettings | None = None):
        self.description = description
        self.guard = SafetyGuard(load_franka(description), settings)

    def check(self, names: Sequence[str], positions: np.ndarray, times: np.ndarray, gripper: Sequence[float],
              current_q: np.ndarray) -> CheckedTrajectory:
        """Accept (reordered to URDF order) or raise TrajectoryRejected naming the limits and waypoints."""
        try:
            trajectory = JointTrajectoryData(tuple(str(n) for n in names), np.asarray(positions, dtype=float),
                                             np.asarray(times, dtype=float))
        except MessageFormatError as exc:
            raise TrajectoryRejected(f"malformed trajectory: {exc}") from None
        gripper_values = np.asarray(gripper, dtype=float).ravel()
        violations = self.guard.check(trajectory, np.asarray(current_q, dtype=float), 0.0,
                                      gripper_values if gripper_values.size else None)
        if violations:
            raise TrajectoryRejected("; ".join(str(v) for v in violations))
        order = [trajectory.names.index(name) for name in self.description.joint_names]
        return CheckedTrajectory(positions=trajectory.positions[:, order], times=trajectory.times,
                                 gripper=gripper_values if gripper_values.size else None)
