"""Collision world: self-collision, boxes, padding, the depth scene as an octree, dense path checks."""

from __future__ import annotations

import numpy as np
import pytest

from kalm_planner.collision import Box, CollisionWorld, coarse_to_fine, interpolate
from kalm_planner.description import READY_POSE
from kalm_planner.feasibility import default_table
from kalm_planner.ik import IkSettings, IkSolver
from tests.kalm_planner.conftest import tool_pose

FOLDED = np.array([0.0, 0.3, 0.0, -3.0, 0.0, 0.6, 0.0])  # wrist folded back onto the base column


def _q_with_tool_at(franka, position):
    result = IkSolver(franka, IkSettings()).solve(tool_pose(position), seed=READY_POSE)
    assert result.success
    return result.q


def test_ready_pose_is_free_and_folded_arm_collides_with_itself(franka):
    world = CollisionWorld(franka, [default_table()])
    assert world.is_valid(READY_POSE)
    assert not world.is_valid(FOLDED)
    assert "panda_link1" in world.describe(FOLDED) and "panda_link7" in world.describe(FOLDED)
    assert CollisionWorld(franka, self_collision=False).is_valid(FOLDED)


def test_tool_below_the_table_top_collides_with_the_table(franka):
    q_low = _q_with_tool_at(franka, [0.5, 0.0, -0.03])
    q_high = _q_with_tool_at(franka, [0.5, 0.0, 0.10])
    world = CollisionWorld(franka, [default_table()])
    assert not world.is_valid(q_low) and "box:table" in world.describe(q_low)
    assert world.is_valid(q_high)


def test_padding_keeps_a_clearance(franka):
    q = _q_with_tool_at(franka, [0.5, 0.0, 0.30])
    # box top 3 cm below the fingertip spheres' lowest point (tool z - 1.5 cm radius)
    box = Box("block", center=np.array([0.5, 0.0, 0.30 - 0.015 - 0.03 - 0.05]), size=np.array([0.1, 0.1, 0.1]))
    assert CollisionWorld(franka, [box]).is_valid(q)
    assert CollisionWorld(franka, [box], padding=0.02).is_valid(q)
    assert not CollisionWorld(franka, [box], padding=0.04).is_valid(q)


def test_scene_points_become_an_octree_obstacle(franka):
    q = _q_with_tool_at(franka, [0.5, 0.0, 0.25])
    grid = np.stack(np.meshgrid(*[np.linspace(-0.04, 0.04, 9)] * 3), -1).reshape(-1, 3)
    cube_at_tool = grid + [0.5, 0.0, 0.25]
    world = CollisionWorld(franka, scene_points=cube_at_tool, scene_resolution=0.01)
    assert world.scene_point_count == len(grid)
    assert not world.is_valid(q) and "scene" in world.describe(q)
    assert CollisionWorld(franka, scene_points=cube_at_tool + [0.0, 0.5, 0.0], scene_resolution=0.01).is_valid(q)


def test_first_invalid_finds_a_thin_obstacle_between_free_waypoints(franka):
    q_left = _q_with_tool_at(franka, [0.45, -0.3, 0.2])
    q_right = _q_with_tool_at(franka, [0.45, 0.3, 0.2])
    wall = Box("wall", center=np.array([0.45, 0.0, 0.2]), size=np.array([0.4, 0.01, 0.4]))
    world = CollisionWorld(franka, [wall])
    assert world.is_valid(q_left) and world.is_valid(q_right)
    hit = world.first_invalid(np.stack([q_left, q_right]), max_step=0.01)
    assert hit is not None and hit[0] == 0
    assert not world.is_valid(hit[1])
    assert CollisionWorld(franka).first_invalid(np.stack([q_left, q_right])) is None


def test_bad_boxes_are_named():
    with pytest.raises(ValueError, match="box 'shelf'.size: every edge must be > 0"):
        Box("shelf", center=np.zeros(3), size=np.array([0.1, 0.0, 0.1]))
    with pytest.raises(ValueError, match="box 'shelf'.center"):
        Box("shelf", center=np.array([0.0, np.nan, 0.0]), size=np.ones(3))


def test_interpolation_keeps_every_joint_step_small_and_visits_every_sample():
    path = np.stack([np.zeros(7), np.r_[0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], np.r_[0.1, -0.05, 0, 0, 0, 0, 0.3]])
    samples, segments = interpolate(path, 0.01)
    np.testing.assert_allclose(samples[[0, -1]], path[[0, -1]])
    assert np.abs(np.diff(samples, axis=0)).max() <= 0.01 + 1e-12
    assert segments[0] == 0 and segments[-1] == 1 and len(samples) == 1 + 10 + 30
    for count in (1, 2, 17, 100):
        assert sorted(coarse_to_fine(count).tolist()) == list(range(count))


def test_workspace_makes_a_tool_outside_the_box_invalid_and_says_so(franka):
    from kalm_planner.workspace import Workspace

    low = Workspace(lower=(-0.3, -0.8, 0.7), upper=(1.0, 0.8, 1.2))  # the ready pose's tool is at z ~ 0.48
    world = CollisionWorld(franka, [default_table()], workspace=low)
    assert not world.is_valid(READY_POSE)
    assert "outside the workspace [-0.3, -0.8, 0.7]..[1.0, 0.8, 1.2]" in world.describe(READY_POSE)
    assert CollisionWorld(franka, [default_table()], workspace=Workspace()).is_valid(READY_POSE)


def _box_below(franka, q, gap):
    """A 10 cm cube under the hand at q whose top lies `gap` m below where it would touch the arm."""
    tool = franka.tool_pose(q)[:3, 3]

    def box(top):
        return Box("below", np.r_[tool[:2], top - 0.05], np.full(3, 0.1))

    free, touching = tool[2] - 0.2, tool[2] + 0.05
    for _ in range(30):
        middle = (free + touching) / 2
        free, touching = (middle, touching) if CollisionWorld(franka, [box(middle)]).is_valid(q) else (free, middle)
    return box(free - gap)


def test_padding_is_relaxed_only_near_a_start_inside_it(franka):
    q = _q_with_tool_at(franka, [0.5, 0.0, 0.2])
    box = _box_below(franka, q, 0.005)
    world = CollisionWorld(franka, [box], padding=0.01)
    assert not world.is_valid(q) and world.unpadded_valid(q)
    assert world.relax_near(q, 0.03) and world.relaxed and world.is_valid(q)
    solver = IkSolver(franka)
    tool = franka.tool_pose(q)
    lower, into, aside = tool.copy(), tool.copy(), tool.copy()
    lower[2, 3] -= 0.003  # 2 mm above the box: inside the padding, near the start
    into[2, 3] -= 0.01  # through the box top
    aside[1, 3] += 0.04  # 4 cm aside at the same height: still over the box, farther than 3 cm from the start
    q_lower, q_into, q_aside = (solver.solve_from(target, q).q for target in (lower, into, aside))
    assert world.is_valid(q_lower) and not world.is_valid(q_into) and not world.is_valid(q_aside)
    assert CollisionWorld(franka, [box]).is_valid(q_aside)  # only the padding rejects it
    touching = CollisionWorld(franka, [_box_below(franka, q, -0.002)], padding=0.01)
    assert not touching.relax_near(q, 0.03) and not touching.relaxed and not touching.is_valid(q)
