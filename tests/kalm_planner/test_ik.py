"""DLS IK: single poses from several seeds, limits, whole trajectories without branch flips, clear failures."""

from __future__ import annotations

import numpy as np
import pytest

from kalm_planner.description import FR3_LIMITS, READY_POSE
from kalm_planner.ik import IkSettings, IkSolver, TrajectoryIkFailure
from tests.kalm_planner.conftest import line_candidate, tool_pose


@pytest.fixture(scope="module")
def solver(franka):
    return IkSolver(franka)


def _pose_error(franka, q, target):
    reached = franka.tool_pose(q)
    rotation = reached[:3, :3].T @ target[:3, :3]
    angle = np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1, 1))
    return np.linalg.norm(reached[:3, 3] - target[:3, 3]), angle


def test_random_reachable_poses_are_solved_within_limits(franka, solver):
    rng = np.random.default_rng(3)
    solved = 0
    for q_true in rng.uniform(FR3_LIMITS.lower, FR3_LIMITS.upper, size=(40, 7)):
        target = franka.tool_pose(q_true)
        result = solver.solve(target)
        if result.success:
            solved += 1
            position_error, rotation_error = _pose_error(franka, result.q, target)
            assert position_error < 1e-4 and rotation_error < 1e-3
            assert FR3_LIMITS.contains(result.q)
    assert solved >= 38  # DLS from 10 seeds; the misses are configurations pinned at joint limits


def test_seed_near_a_solution_returns_that_branch(franka, solver):
    q_true = READY_POSE + np.array([0.3, 0.2, -0.2, 0.3, 0.1, -0.2, 0.4])
    result = solver.solve(franka.tool_pose(q_true), seed=q_true + 0.02)
    assert result.success
    assert np.abs(result.q - q_true).max() < 0.05


def test_null_space_term_pulls_towards_the_rest_posture(franka):
    """Same targets and seeds: with the rest-posture term the solutions end nearer the rest posture."""
    rng = np.random.default_rng(0)
    problems = [(READY_POSE + rng.uniform(-0.5, 0.5, 7), rng.uniform(-0.4, 0.4, 7)) for _ in range(30)]
    distances = {}
    for gain in (0.0, 0.2):
        solver = IkSolver(franka, IkSettings(null_space_gain=gain))
        results = [solver.solve_from(franka.tool_pose(q), q + offset) for q, offset in problems]
        assert all(r.success for r in results)
        distances[gain] = np.mean([np.linalg.norm(r.q - READY_POSE) for r in results])
    assert distances[0.2] < distances[0.0] - 0.05


def test_trajectory_follows_48_poses_continuously(franka, solver):
    candidate = line_candidate([0.45, -0.25, 0.35], [0.55, 0.25, 0.12])
    result = solver.solve_trajectory(candidate.poses, seed=READY_POSE)
    assert result.success, result.message
    assert result.q.shape == (48, 7)
    assert np.abs(np.diff(result.q, axis=0)).max() < 0.2  # no branch flip between neighbouring poses
    for q, pose in zip(result.q, candidate.poses, strict=True):
        position_error, rotation_error = _pose_error(franka, q, pose)
        assert position_error < 1e-4 and rotation_error < 1e-3
        assert FR3_LIMITS.contains(q)


def test_pose_beyond_the_reach_bound_is_rejected_without_iterating(solver):
    result = solver.solve_trajectory(np.stack([tool_pose([1.6, 0.0, 0.3])]), seed=READY_POSE)
    assert not result.success
    assert result.failure == TrajectoryIkFailure.UNREACHABLE
    assert "pose 0 is out of reach" in result.message and "beyond the arm's 1.090 m reach" in result.message
    assert solver.solve(tool_pose([1.6, 0.0, 0.3])).iterations == 0


def test_pose_inside_the_reach_bound_but_unreachable_is_out_of_reach(solver):
    # 0.97 m above the shoulder with the tool pointing down: the wrist would have to be higher still
    target = tool_pose([0.0, 0.0, 1.3])
    assert solver.reach_excess(target) < 0
    result = solver.solve_trajectory(np.stack([target]), seed=READY_POSE)
    assert result.failure == TrajectoryIkFailure.UNREACHABLE
    assert "best tool error" in result.message


def test_trajectory_leaving_reach_half_way_names_the_pose(solver):
    candidate = line_candidate([0.5, 0.0, 0.3], [1.5, 0.0, 0.3], count=20)
    result = solver.solve_trajectory(candidate.poses, seed=READY_POSE)
    assert not result.success
    assert 0 < result.failed_index < 20
    assert f"pose {result.failed_index}" in result.message


def test_bad_poses_raise_errors_that_name_the_pose(solver):
    poses = line_candidate([0.5, 0.0, 0.3], [0.5, 0.1, 0.3], count=5).poses
    poses[3, 1, 3] = np.nan
    with pytest.raises(ValueError, match=r"poses\[3\]: contains NaN"):
        solver.solve_trajectory(poses)
    skewed = line_candidate([0.5, 0.0, 0.3], [0.5, 0.1, 0.3], count=2).poses
    skewed[1, :3, :3] *= 2.0
    with pytest.raises(ValueError, match=r"poses\[1\]: the rotation block is not a proper rotation"):
        solver.solve_trajectory(skewed)
    with pytest.raises(ValueError, match=r"expected \(H, 4, 4\)"):
        solver.solve_trajectory(np.zeros((3, 3, 3)))


def test_branch_search_goes_on_with_more_seeds_on_demand(franka, solver):
    from kalm_planner.ik import BranchSearch

    seeds = solver.seeds(READY_POSE)
    stream = solver.seed_stream(READY_POSE)
    first = [next(stream) for _ in range(len(seeds) + 5)]
    for a, b in zip(first, seeds, strict=False):
        np.testing.assert_array_equal(a, b)
    poses = np.stack([tool_pose(p) for p in np.linspace([0.5, 0.2, 0.3], [0.5, 0.2, 0.2], 12)])
    search = BranchSearch(solver, poses, READY_POSE)
    few = []
    while (branch := search.next_branch(len(seeds))) is not None:
        few.append(branch)
    assert search.seeds_tried == len(seeds) and few
    while (branch := search.next_branch(60)) is not None:
        few.append(branch)
    assert search.seeds_tried == 60 and len(few) > len(seeds) // 3
    for branch in few:  # distinct first-pose solutions, each a continuous path
        assert np.abs(np.diff(branch, axis=0)).max() <= solver.settings.max_joint_jump
    unreachable = BranchSearch(solver, np.stack([tool_pose([1.6, 0.0, 0.3])] * 3), READY_POSE)
    assert unreachable.out_of_reach and unreachable.next_branch(400) is None
    assert "out of reach" in unreachable.failure().message
