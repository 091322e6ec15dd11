"""RRT-Connect approach planning: around a wall, straight when free, clear statuses when impossible."""

from __future__ import annotations

import numpy as np
import pytest

from kalm_planner.collision import Box, CollisionWorld
from kalm_planner.description import READY_POSE
from kalm_planner.feasibility import default_table
from kalm_planner.ik import IkSolver
from kalm_planner.planning import PlannerSettings, PlanStatus, plan_joint_path
from tests.kalm_planner.conftest import tool_pose

WALL = Box("wall", center=np.array([0.55, 0.0, 0.2]), size=np.array([0.3, 0.04, 0.4]))


@pytest.fixture(scope="module")
def left_right(franka):
    solver = IkSolver(franka)
    left = solver.solve(tool_pose([0.5, -0.3, 0.15]), seed=READY_POSE)
    right = solver.solve(tool_pose([0.5, 0.3, 0.15]), seed=left.q)
    assert left.success and right.success
    return left.q, right.q


def test_wall_blocking_the_straight_path_is_planned_around(franka, left_right):
    q_left, q_right = left_right
    world = CollisionWorld(franka, [default_table(), WALL], padding=0.01)
    assert world.first_invalid(np.stack([q_left, q_right])) is not None  # the straight joint path hits it
    result = plan_joint_path(world, q_left, q_right, PlannerSettings(time_limit=2.0))
    assert result.status == PlanStatus.SOLVED, result.message
    assert result.used_rrt and len(result.path) >= 3
    np.testing.assert_allclose(result.path[0], q_left)
    np.testing.assert_allclose(result.path[-1], q_right)
    # independent recheck: finer than the planner's, without the padding
    unpadded = CollisionWorld(franka, [default_table(), WALL])
    assert unpadded.first_invalid(result.path, max_step=0.002) is None
    limits = franka.description.limits
    assert np.all(result.path >= limits.lower) and np.all(result.path <= limits.upper)


def test_free_straight_path_needs_no_rrt(franka, left_right):
    q_left, q_right = left_right
    result = plan_joint_path(CollisionWorld(franka, [default_table()]), q_left, q_right)
    assert result.status == PlanStatus.SOLVED and not result.used_rrt
    assert len(result.path) == 2


def test_start_or_goal_in_collision_is_reported(franka, left_right):
    q_left, q_right = left_right
    block = Box("block", center=np.array([0.5, 0.3, 0.15]), size=np.array([0.1, 0.1, 0.1]))
    world = CollisionWorld(franka, [block])
    goal = plan_joint_path(world, q_left, q_right)
    assert goal.status == PlanStatus.INVALID_GOAL and "box:block" in goal.message
    start = plan_joint_path(world, q_right, q_left)
    assert start.status == PlanStatus.INVALID_START and "start state in collision" in start.message


class IslandWorld(CollisionWorld):
    """Free only within 0.2 rad of the start and the goal: two islands no path connects."""

    def __init__(self, franka, start, goal):
        super().__init__(franka)
        self.centres = np.stack([start, goal])

    def is_valid(self, q):
        return bool((np.abs(self.centres - np.asarray(q)).max(axis=1) < 0.2).any())


def test_disconnected_goal_times_out(franka, left_right):
    q_left, q_right = left_right
    world = IslandWorld(franka, q_left, q_right)
    result = plan_joint_path(world, q_left, q_right, PlannerSettings(time_limit=0.2))
    assert result.status == PlanStatus.TIMEOUT and result.path is None
    assert "no path in 0.200 s" in result.message
    assert 0.2 <= result.planning_time < 1.0


def test_start_or_goal_beyond_a_joint_limit_is_refused_naming_the_joint(franka, left_right):
    q_left, q_right = left_right
    world = CollisionWorld(franka, [default_table()])
    beyond = q_right.copy()
    beyond[3] = franka.description.limits.upper[3] + 0.3
    goal = plan_joint_path(world, q_left, beyond)
    assert goal.status == PlanStatus.INVALID_GOAL and goal.path is None
    assert "goal state: joint4 = 0.1482 rad is outside its limits [-3.0421, -0.1518]" in goal.message
    start = plan_joint_path(world, beyond, q_left)
    assert start.status == PlanStatus.INVALID_START and "start state: joint4" in start.message


def test_the_same_seed_replays_the_same_rrt_path(franka, left_right):
    q_left, q_right = left_right
    world = CollisionWorld(franka, [default_table(), WALL], padding=0.01)
    settings = PlannerSettings(time_limit=2.0)
    paths = [plan_joint_path(world, q_left, q_right, settings, seed=seed).path for seed in (3, 3, 4)]
    np.testing.assert_array_equal(paths[0], paths[1])
    assert paths[0].shape != paths[2].shape or not np.allclose(paths[0], paths[2])
    with pytest.raises(ValueError, match=r"seed must be an integer in \[1, 4294967295\], got 0"):
        plan_joint_path(world, q_left, q_right, settings, seed=0)
