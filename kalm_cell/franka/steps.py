"""Split an ExecuteTrajectory goal into what franka_ros2 executes: arm segments and gripper actions.

The arm controller (FollowJointTrajectory) knows nothing of the gripper, so the trajectory is cut at every waypoint
where the gripper value crosses `threshold`: move the arm to that waypoint, run the gripper action (Move to open,
Grasp to close), continue from the same waypoint. The arm rests at every cut, so each segment ends (and a segment
after a cut starts) with zero velocities and accelerations where the goal gives them: a JointTrajectoryController
with `allow_nonzero_velocity_at_trajectory_end: false` (its default) rejects a trajectory that ends in motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kalm_msgs_py.trajectory import JointTrajectoryData


@dataclass(frozen=True)
class GripperSettings:
    threshold: float = 0.5  # gripper values >= threshold mean open
    open_width: float = 0.08  # m, franka_msgs Move target
    grasp_width: float = 0.0  # m, franka_msgs Grasp target
    speed: float = 0.1  # m/s
    force: float = 30.0  # N
    epsilon_inner: float = 0.005  # m: Grasp succeeds for widths in [grasp_width - inner, grasp_width + outer]
    epsilon_outer: float = 0.08


@dataclass(frozen=True)
class ArmStep:
    trajectory: JointTrajectoryData  # times re-based to start at 0
    first_point: int  # index of its first point in the goal trajectory


@dataclass(frozen=True)
class GripperStep:
    open: bool
    at_point: int  # goal waypoint at which the gripper acts


def execution_steps(trajectory: JointTrajectoryData, gripper: np.ndarray | None, settings: GripperSettings,
                    gripper_open_now: bool | None = None) -> list[ArmStep | GripperStep]:
    """Arm segments and gripper actions in execution order. An empty `gripper` holds the gripper as it is."""
    count = len(trajectory.times)
    if gripper is None or len(gripper) == 0:
        return [_segment(trajectory, 0, count - 1)] if count > 1 else []
    is_open = np.asarray(gripper, dtype=float) >= settings.threshold
    steps: list[ArmStep | GripperStep] = []
    if gripper_open_now is None or bool(is_open[0]) != gripper_open_now:
        steps.append(GripperStep(open=bool(is_open[0]), at_point=0))
    start = 0
    for index in np.flatnonzero(is_open[1:] != is_open[:-1]) + 1:
        if index > start:
            steps.append(_segment(trajectory, start, int(index)))
        steps.append(GripperStep(open=bool(is_open[index]), at_point=int(index)))
        start = int(index)
    if count - 1 > start:
        steps.append(_segment(trajectory, start, count - 1))
    return steps


def _segment(trajectory: JointTrajectoryData, first: int, last: int) -> ArmStep:
    """Points first..last, times re-based to 0, at rest at the end (and at the start unless it is the goal's first
    point, which the goal leaves to the arm's state)."""
    points = slice(first, last + 1)
    times = trajectory.times[points] - trajectory.times[first]
    part = JointTrajectoryData(trajectory.names, trajectory.positions[points], times,
                               _at_rest(trajectory.velocities, points, first > 0),
                               _at_rest(trajectory.accelerations, points, first > 0))
    return ArmStep(trajectory=part, first_point=first)


def _at_rest(values: np.ndarray | None, points: slice, at_start: bool) -> np.ndarray | None:
    """A copy of `values[points]` with its last row (and its first, if `at_start`) zeroed; None stays None."""
    if values is None:
        return None
    part = np.array(values[points], dtype=float)
    part[-1] = 0.0
    if at_start:
        part[0] = 0.0
    return part
