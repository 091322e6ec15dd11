"""kalm_cell.franka.steps: where a goal is cut into arm segments and gripper actions, and that each segment ends at
rest (a JointTrajectoryController with allow_nonzero_velocity_at_trajectory_end: false rejects one that does not)."""

from __future__ import annotations

import numpy as np

from kalm_cell.franka.steps import ArmStep, GripperSettings, GripperStep, execution_steps
from kalm_msgs_py.trajectory import JointTrajectoryData

NAMES = tuple(f"fr3_joint{i}" for i in range(1, 8))


def _moving(points: int = 9, accelerations: bool = True) -> JointTrajectoryData:
    """A trajectory with non-zero velocities (and accelerations) at every point."""
    times = np.linspace(0.0, 2.0, points)
    positions = np.outer(np.sin(times), np.ones(7))
    velocities = np.outer(np.cos(times) + 0.5, np.ones(7))
    return JointTrajectoryData(NAMES, positions, times, velocities,
                               np.outer(-np.sin(times) - 0.5, np.ones(7)) if accelerations else None)


def test_segments_are_cut_where_the_gripper_crosses_its_threshold():
    gripper = np.array([1.0, 1.0, 1.0, 0.2, 0.2, 0.2, 0.9, 0.9, 0.9])  # close at 3, open at 6
    steps = execution_steps(_moving(), gripper, GripperSettings(), gripper_open_now=True)
    assert [type(s).__name__ for s in steps] == ["ArmStep", "GripperStep", "ArmStep", "GripperStep", "ArmStep"]
    assert [s.first_point for s in steps if isinstance(s, ArmStep)] == [0, 3, 6]
    assert [(s.open, s.at_point) for s in steps if isinstance(s, GripperStep)] == [(False, 3), (True, 6)]
    assert [len(s.trajectory.times) for s in steps if isinstance(s, ArmStep)] == [4, 4, 3]


def test_every_segment_ends_at_rest_and_keeps_the_goal_between_its_ends():
    trajectory = _moving()
    gripper = np.array([1.0, 1.0, 1.0, 0.2, 0.2, 0.2, 0.9, 0.9, 0.9])
    arm = [s for s in execution_steps(trajectory, gripper, GripperSettings(), True) if isinstance(s, ArmStep)]
    for step in arm:
        segment = step.trajectory
        np.testing.assert_array_equal(segment.velocities[-1], 0.0)
        np.testing.assert_array_equal(segment.accelerations[-1], 0.0)
        np.testing.assert_allclose(segment.times, trajectory.times[step.first_point:][:len(segment.times)]
                                   - trajectory.times[step.first_point])
        inner = slice(step.first_point + 1, step.first_point + len(segment.times) - 1)
        np.testing.assert_array_equal(segment.velocities[1:-1], trajectory.velocities[inner])
        np.testing.assert_array_equal(segment.accelerations[1:-1], trajectory.accelerations[inner])
    # after a cut the arm starts from rest; the goal's own first point is left as the goal gives it
    np.testing.assert_array_equal(arm[0].trajectory.velocities[0], trajectory.velocities[0])
    for step in arm[1:]:
        np.testing.assert_array_equal(step.trajectory.velocities[0], 0.0)
        np.testing.assert_array_equal(step.trajectory.accelerations[0], 0.0)


def test_an_uncut_trajectory_ends_at_rest_and_the_goal_is_not_modified():
    trajectory = _moving(accelerations=False)
    before = trajectory.velocities.copy()
    [step] = execution_steps(trajectory, np.array([]), GripperSettings())
    np.testing.assert_array_equal(step.trajectory.velocities[-1], 0.0)
    np.testing.assert_array_equal(step.trajectory.velocities[:-1], before[:-1])
    assert step.trajectory.accelerations is None
    np.testing.assert_array_equal(trajectory.velocities, before)  # the goal's own arrays stay as they were


def test_positions_only_trajectories_stay_positions_only():
    trajectory = JointTrajectoryData(NAMES, np.zeros((3, 7)), np.array([0.0, 0.5, 1.0]))
    [step] = execution_steps(trajectory, None, GripperSettings())
    assert step.trajectory.velocities is None and step.trajectory.accelerations is None
