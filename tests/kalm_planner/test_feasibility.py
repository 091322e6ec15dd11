"""Candidate selection: first feasible candidate in order, per-candidate reasons, limits, bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kalm_planner.collision import Box, CollisionWorld
from kalm_planner.description import READY_POSE
from kalm_planner.feasibility import (
    FeasibilityChecker,
    FeasibilitySettings,
    InvalidRequestError,
    Reason,
    default_table,
)
from kalm_planner.planning import PlannerSettings
from kalm_planner.timing import limit_violation
from tests.kalm_planner.conftest import Candidate, line_candidate

WALL = Box("wall", center=np.array([0.55, 0.0, 0.2]), size=np.array([0.3, 0.04, 0.4]))
REACHABLE = line_candidate([0.5, 0.3, 0.2], [0.5, 0.3, 0.1])
UNREACHABLE = line_candidate([0.9, 0.0, 1.15], [0.95, 0.0, 1.15])  # inside the workspace, beyond the arm's reach
# within the reach bound, so IK has to iterate before it gives up: above the shoulder, tool pointing down
UNREACHABLE_SLOW = line_candidate([0.0, 0.0, 1.19], [0.0, 0.05, 1.19])


@pytest.fixture(scope="module")
def checker(franka):
    return FeasibilityChecker(franka)


@pytest.fixture(scope="module")
def wall_checker(franka):
    settings = FeasibilitySettings(boxes=(default_table(), WALL), planner=PlannerSettings(time_limit=1.0),
                                   request_time_limit=5.0)
    return FeasibilityChecker(franka, settings)


@pytest.fixture(scope="module")
def q_left(wall_checker):
    result = wall_checker.ik.solve(line_candidate([0.5, -0.3, 0.15], [0.5, -0.3, 0.15], 1).poses[0], READY_POSE)
    assert result.success
    return result.q


def test_reason_codes_are_the_service_constants():
    from kalm_msgs.srv import CheckFeasibility

    for reason in Reason:
        assert getattr(CheckFeasibility.Request, f"REASON_{reason.name}") == reason.value


def test_first_feasible_candidate_is_chosen_and_earlier_ones_say_why(checker):
    result = checker.check([UNREACHABLE, UNREACHABLE_SLOW, REACHABLE, REACHABLE], READY_POSE)
    assert result.success and result.chosen_index == 2
    assert [v.reason for v in result.verdicts] == [Reason.NO_IK, Reason.NO_IK, Reason.NONE, Reason.NONE]
    assert "out of reach" in result.verdicts[0].message and "out of reach" in result.verdicts[1].message
    assert result.verdicts[2].message == "" and result.verdicts[3].message == ""
    np.testing.assert_allclose(result.approach.positions[0], READY_POSE)
    np.testing.assert_allclose(result.approach.positions[-1], result.execution.positions[0])
    assert result.execution.positions.shape == (48, 7)
    np.testing.assert_array_equal(result.execution_gripper, REACHABLE.gripper)


def test_execution_follows_the_candidate_poses(checker, franka):
    result = checker.check([REACHABLE], READY_POSE)
    for q, pose in zip(result.execution.positions, REACHABLE.poses, strict=True):
        assert np.linalg.norm(franka.tool_pose(q)[:3, 3] - pose[:3, 3]) < 1e-4


def test_wall_between_start_and_first_pose_is_planned_around(wall_checker, franka, q_left):
    straight = np.stack([q_left, wall_checker.ik.solve(REACHABLE.poses[0], q_left).q])
    assert CollisionWorld(franka, [WALL]).first_invalid(straight) is not None
    result = wall_checker.check([REACHABLE], q_left)
    assert result.success, result.verdicts
    unpadded = CollisionWorld(franka, [default_table(), WALL])
    assert unpadded.first_invalid(result.approach.positions, max_step=0.002) is None
    assert unpadded.first_invalid(result.execution.positions, max_step=0.002) is None


def test_every_returned_trajectory_respects_the_limits(checker, franka):
    settings = checker.settings.timing
    limits = franka.description.limits
    targets = [([0.4, -0.4, 0.3], [0.6, -0.2, 0.1]), ([0.3, 0.4, 0.5], [0.5, 0.5, 0.2]),
               ([0.6, 0.0, 0.15], [0.7, 0.0, 0.05]), ([0.35, -0.1, 0.6], [0.35, 0.1, 0.6])]
    for start, end in targets:
        result = checker.check([line_candidate(start, end)], READY_POSE)
        assert result.success, result.verdicts
        for timed in (result.approach, result.execution):
            assert limit_violation(timed, limits, settings.velocity_scale, settings.acceleration_scale) == ""
            assert np.all(np.diff(timed.times) > 0)
            assert np.all(timed.positions >= limits.lower) and np.all(timed.positions <= limits.upper)


def test_execution_leaving_the_workspace_is_rejected(checker):
    leaves = line_candidate([0.5, 0.0, 0.2], [0.5, 0.0, -0.1])  # ends 10 cm below the table top
    result = checker.check([leaves], READY_POSE)
    assert not result.success and result.chosen_index == -1
    assert result.verdicts[0].reason == Reason.WORKSPACE
    assert "pose" in result.verdicts[0].message and "outside the workspace" in result.verdicts[0].message


def test_execution_into_a_fixed_obstacle_is_a_collision(franka):
    shelf = Box("shelf", center=np.array([0.5, 0.3, 0.05]), size=np.array([0.2, 0.2, 0.06]))
    checker = FeasibilityChecker(franka, FeasibilitySettings(boxes=(default_table(), shelf)))
    result = checker.check([line_candidate([0.5, 0.3, 0.3], [0.5, 0.3, 0.05])], READY_POSE)
    assert result.verdicts[0].reason == Reason.COLLISION
    assert "execution in collision" in result.verdicts[0].message and "box:shelf" in result.verdicts[0].message


def test_planner_timeout_is_its_own_reason(franka):
    # one IK seed (the start): the one branch whose approach the wall blocks, with no time to plan around it
    settings = FeasibilitySettings(boxes=(default_table(), WALL), planner=PlannerSettings(time_limit=1e-4),
                                   request_time_limit=5.0, max_ik_seeds=1)
    checker = FeasibilityChecker(franka, settings)
    q_left = checker.ik.solve(line_candidate([0.5, -0.3, 0.15], [0.5, -0.3, 0.15], 1).poses[0], READY_POSE).q
    result = checker.check([REACHABLE], q_left)
    assert result.verdicts[0].reason == Reason.PLANNER_TIMEOUT, result.verdicts


def test_request_time_budget_bounds_many_candidates(franka, q_left):
    settings = FeasibilitySettings(boxes=(default_table(), WALL), request_time_limit=0.05)
    result = FeasibilityChecker(franka, settings).check([UNREACHABLE_SLOW] * 30 + [REACHABLE], q_left)
    assert result.seconds["total"] < 1.0
    assert result.verdicts[-1].reason == Reason.PLANNER_TIMEOUT
    assert "time budget" in result.verdicts[-1].message


def test_bad_candidates_are_rejected_individually(checker):
    nan_pose = line_candidate([0.5, 0.3, 0.2], [0.5, 0.3, 0.1])
    nan_pose.poses[7, 0, 3] = np.nan
    short_gripper = Candidate(REACHABLE.poses, np.ones(3))
    undecodable = ValueError("candidates[3].poses[0].orientation: quaternion norm 0.000000 is not 1")
    result = checker.check([nan_pose, short_gripper, Candidate(np.zeros((0, 4, 4)), np.zeros(0)), undecodable,
                            REACHABLE], READY_POSE)
    assert [v.reason for v in result.verdicts[:4]] == [Reason.INVALID_INPUT] * 4
    assert "poses[7]: contains NaN" in result.verdicts[0].message
    assert "gripper: 3 values for 48 poses" in result.verdicts[1].message
    assert "H >= 1" in result.verdicts[2].message
    assert "quaternion norm" in result.verdicts[3].message
    assert result.chosen_index == 4


def test_bad_start_state_is_a_request_error(checker):
    with pytest.raises(InvalidRequestError, match="start_state: expected 7 arm joint positions, got 6"):
        checker.check([REACHABLE], READY_POSE[:6])
    with pytest.raises(InvalidRequestError, match="start_state: non-finite"):
        checker.check([REACHABLE], np.r_[READY_POSE[:6], np.nan])
    with pytest.raises(InvalidRequestError, match=r"joint4 = 0.5000 rad is outside its limits"):
        checker.check([REACHABLE], np.r_[READY_POSE[:3], 0.5, READY_POSE[4:]])


def test_start_state_in_collision_rejects_every_candidate(checker):
    folded = np.array([0.0, 0.3, 0.0, -3.0, 0.0, 0.6, 0.0])
    result = checker.check([REACHABLE, REACHABLE], folded)
    assert not result.success
    assert all(v.reason == Reason.COLLISION and "start state in collision" in v.message for v in result.verdicts)


def test_empty_or_invalid_depth_is_a_request_error(checker):
    from tests.kalm_planner.test_scene import Intrinsics, looking_down

    with pytest.raises(InvalidRequestError, match="depth: expected a non-empty"):
        checker.scene_points(np.zeros((0, 0), np.float32), Intrinsics(), looking_down(1.0), READY_POSE)
    with pytest.raises(InvalidRequestError, match="depth: no valid pixel"):
        checker.scene_points(np.full((48, 64), np.nan, np.float32), Intrinsics(), looking_down(1.0), READY_POSE)


def test_depth_wall_is_avoided_and_keypoint_region_lets_the_tool_reach_the_object(franka):
    """A depth image of a box on the table: blocked as an obstacle, reachable once its keypoint is given."""
    from tests.kalm_planner.test_scene import Intrinsics, looking_down

    # Synthetic depth from a camera 1 m above (0.5, 0): a 12 cm tall block of 10 x 10 cm around (0.5, 0.3).
    height, width, focal = 120, 160, 100.0
    intrinsics = Intrinsics(fx=focal, fy=focal, cx=(width - 1) / 2, cy=(height - 1) / 2)
    camera = looking_down(1.0)
    rows, cols = np.mgrid[0:height, 0:width]
    depth = np.full((height, width), 1.0, np.float32)  # the table top
    x = 0.5 + (cols - intrinsics.cx) / focal * 0.88
    y = -(rows - intrinsics.cy) / focal * 0.88
    depth[(np.abs(x - 0.5) < 0.05) & (np.abs(y - 0.3) < 0.05)] = 0.88
    checker = FeasibilityChecker(franka)
    touches_block_top = line_candidate([0.5, 0.3, 0.135], [0.5, 0.3, 0.125])
    blocked = checker.scene_points(depth, intrinsics, camera, READY_POSE)
    assert len(blocked) > 0 and blocked[:, 2].max() == pytest.approx(0.12, abs=0.011)
    result = checker.check([touches_block_top], READY_POSE, blocked)
    assert result.verdicts[0].reason == Reason.COLLISION and "scene" in result.verdicts[0].message
    free = checker.scene_points(depth, intrinsics, camera, READY_POSE, keypoints=np.array([[0.5, 0.3, 0.12]]))
    assert len(free) < len(blocked)
    assert checker.check([touches_block_top], READY_POSE, free).success



@pytest.mark.parametrize("limit", [-1.0, 1e9, float("nan"), float("inf")])
def test_out_of_range_time_limits_are_refused(checker, limit):
    with pytest.raises(InvalidRequestError, match=r"request planning_time_limit must be a finite number of seconds "
                                                  r"in \(0, 60\], got .*\(0 = the planner's default\)"):
        checker.check([REACHABLE], READY_POSE, time_limit=limit)
    with pytest.raises(ValueError, match="request_time_limit must be a finite number"):
        FeasibilitySettings(request_time_limit=limit)
    if limit > 0 or limit != limit:  # PlannerSettings itself refuses <= 0
        with pytest.raises(ValueError, match="planning_time_limit must be a finite number"):
            FeasibilitySettings(planner=PlannerSettings(time_limit=limit))


def test_zero_request_time_limit_means_the_default_and_a_valid_one_is_used(checker):
    assert checker.check([REACHABLE], READY_POSE, time_limit=0.0).success
    assert checker.check([REACHABLE], READY_POSE, time_limit=60.0).success


def test_keypoints_far_outside_the_workspace_are_refused_by_index(checker):
    near = np.array([[0.5, 0.3, 0.12], [0.5, 0.3, 0.0]])  # on the table top: inside the keypoint margin
    np.testing.assert_array_equal(checker.keypoints(near), near)
    with pytest.raises(InvalidRequestError, match=r"keypoint_positions: keypoint 1 at \(1e\+06, 0, 0.1\) m is "
                                                  r"outside the workspace"):
        checker.keypoints([[0.5, 0.3, 0.12], [1e6, 0.0, 0.1]])
    with pytest.raises(InvalidRequestError, match="keypoint_positions: contains NaN or inf"):
        checker.keypoints([[np.nan, 0.0, 0.1]])
    from tests.kalm_planner.test_scene import Intrinsics, looking_down

    with pytest.raises(InvalidRequestError, match="keypoint 0 at"):
        checker.scene_points(np.ones((48, 64), np.float32), Intrinsics(), looking_down(1.0), READY_POSE,
                             keypoints=np.array([[0.5, 0.3, -5.0]]))


def test_a_later_ik_round_finds_the_branch_the_first_round_misses(franka):
    """A goal that the first round's seeds (start, rest posture, 8 random) cannot follow continuously: the
    anytime rounds try more seeds within the request's budget."""
    from benchmarks.planner_problems import Candidate as ProblemCandidate
    from benchmarks.planner_problems import Generator, planner_settings

    problem = Generator(franka).problem("elbow", np.random.default_rng([11, 13]))
    candidate = ProblemCandidate(problem.poses, problem.gripper)
    settings = planner_settings(problem)
    shallow = FeasibilityChecker(franka, dataclasses.replace(settings, max_ik_seeds=10)).check([candidate],
                                                                                              problem.start)
    assert not shallow.success and shallow.verdicts[0].reason == Reason.NO_IK
    deep = FeasibilityChecker(franka, settings).check([candidate], problem.start)
    assert deep.success, deep.verdicts
    assert deep.seconds["total"] < settings.request_time_limit + 0.5


def test_start_next_to_a_box_plans_out_with_the_padding_relaxed(franka):
    from benchmarks.planner_problems import Candidate as ProblemCandidate
    from benchmarks.planner_problems import Generator, planner_settings

    problem = Generator(franka).problem("start_near", np.random.default_rng([5, 0]))
    assert CollisionWorld(franka, problem.boxes).is_valid(problem.start)
    assert not CollisionWorld(franka, problem.boxes, padding=0.01).is_valid(problem.start)
    candidate = ProblemCandidate(problem.poses, problem.gripper)
    result = FeasibilityChecker(franka, planner_settings(problem)).check([candidate], problem.start)
    assert result.success, result.verdicts
    assert result.start_relaxed and "start inside the 0.01 m approach padding: relaxed within 0.03 m" in result.message
    unpadded = CollisionWorld(franka, problem.boxes)
    assert unpadded.first_invalid(result.approach.positions, max_step=0.002) is None
    strict = dataclasses.replace(planner_settings(problem), start_escape_distance=0.0)
    refused = FeasibilityChecker(franka, strict).check([candidate], problem.start)
    assert not refused.success and "start state in collision: " in refused.verdicts[0].message


def test_start_beyond_a_limit_or_inside_the_bridges_margin_is_refused_not_clipped(checker):
    upper = checker.limits.upper[3]
    with pytest.raises(InvalidRequestError, match=r"joint4 = -0.1513 rad is outside its limits \[-3.0421, -0.1518\]"):
        checker.check([REACHABLE], np.r_[READY_POSE[:3], upper + 0.0005, READY_POSE[4:]])
    with pytest.raises(InvalidRequestError, match=r"joint4 = -0.1568 rad is within the bridges' 0.01 rad margin"):
        checker.check([REACHABLE], np.r_[READY_POSE[:3], upper - 0.005, READY_POSE[4:]])


def test_non_finite_scene_points_are_dropped_and_counted_and_all_of_them_refused(checker):
    far = np.array([[0.9, -0.7, 1.0], [0.9, -0.7, 1.05], [np.nan, 0.0, 0.0], [0.1, np.inf, 0.2]])
    result = checker.check([REACHABLE], READY_POSE, far)
    assert result.success and result.dropped_scene_points == 2
    assert "(2 non-finite scene points dropped)" in result.message
    with pytest.raises(InvalidRequestError, match="scene_points: all 3 points are NaN or inf"):
        checker.check([REACHABLE], READY_POSE, np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="scene_points: 1 of 2 points are not finite"):
        CollisionWorld(checker.franka, scene_points=far[1:3])


def test_the_same_seed_replays_the_same_approach(wall_checker, q_left):
    first = wall_checker.check([REACHABLE], q_left, seed=5)
    again = wall_checker.check([REACHABLE], q_left, seed=5)
    assert first.success and first.seed == 5
    np.testing.assert_array_equal(first.approach.positions, again.approach.positions)
    others = [wall_checker.check([REACHABLE], q_left, seed=seed).approach.positions for seed in (6, 7, 8)]
    assert any(o.shape != first.approach.positions.shape or not np.allclose(o, first.approach.positions)
               for o in others)
    assert wall_checker.check([REACHABLE], q_left).seed == PlannerSettings().seed
    with pytest.raises(InvalidRequestError, match=r"request seed must be an integer in \[1, 4294967295\]"):
        wall_checker.check([REACHABLE], q_left, seed=-3)


def test_a_branch_the_bridges_would_refuse_is_not_returned(franka, monkeypatch):
    from kalm_planner.safety import Violation

    checker = FeasibilityChecker(franka)
    refuse = [Violation("tool speed", 3, "1.200 m/s > 1.0 m/s")]
    calls = []

    def refuse_once(*args, **kwargs):
        calls.append(1)
        return refuse if len(calls) == 1 else []

    monkeypatch.setattr(checker.guard, "check_positions", refuse_once)
    result = checker.check([REACHABLE], READY_POSE)
    assert result.success and len(calls) >= 2  # retimed more slowly, then accepted
    monkeypatch.setattr(checker.guard, "check_positions", lambda *a, **k: [Violation("collision", 2, "x vs y")])
    result = checker.check([REACHABLE], READY_POSE)
    assert not result.success and result.verdicts[0].reason == Reason.COLLISION
    assert "the bridges would refuse it: collision at waypoint 2: x vs y" in result.verdicts[0].message


def test_settings_beyond_what_the_bridges_accept_are_refused():
    from kalm_planner.ik import IkSettings
    from kalm_planner.timing import TimingSettings

    with pytest.raises(ValueError, match="timing velocity_scale 0.95 exceeds the bridges' velocity_fraction 0.9"):
        FeasibilitySettings(timing=TimingSettings(velocity_scale=0.95))
    with pytest.raises(ValueError, match="ik limit_margin 0.005 rad must exceed the bridges' position_margin"):
        FeasibilitySettings(ik=IkSettings(limit_margin=0.005))


def test_returned_trajectories_keep_the_tool_under_the_bridges_speed_cap(checker, franka):
    """Long swings from the robot's right to its left: at the timing's joint limits alone the tool would move at
    1.3 m/s; toppra's tool-speed constraint keeps it under the bridges' 1 m/s."""
    from kalm_planner.timing import retime_segments

    cap = checker.settings.safety.max_tool_speed

    def top_speed(timed):
        tool = franka.tool_positions(timed.positions)
        return (np.linalg.norm(np.diff(tool, axis=0), axis=1) / np.diff(timed.times)).max()

    for start in ([0.3, -0.5, 0.5], [0.2, -0.6, 0.3]):
        far_start = checker.ik.solve(line_candidate(start, start, 1).poses[0], READY_POSE).q
        result = checker.check([REACHABLE], far_start)
        assert result.success, result.verdicts
        assert top_speed(result.approach) <= cap and top_speed(result.execution) <= cap
        ends = result.approach.positions[[0, -1]]
        assert top_speed(retime_segments(ends, checker.limits, checker.settings.timing)) > 1.2 * cap
