"""The planner node in its own process, called over the graph: choice, reasons, depth scene, markers, bad input."""

from __future__ import annotations

import functools
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import Point
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from visualization_msgs.msg import MarkerArray

from kalm_msgs.srv import CheckFeasibility
from kalm_msgs_py.camera import Intrinsics, intrinsics_to_camera_info
from kalm_msgs_py.image import metres_to_depth_image
from kalm_msgs_py.joints import data_to_joint_state
from kalm_msgs_py.kalm_types import TrajectoryCandidate, candidates_to_msg
from kalm_msgs_py.poses import matrix_to_pose
from kalm_msgs_py.trajectory import joint_trajectory_to_data
from kalm_planner.description import FR3_JOINT_NAMES, READY_POSE
from tests.kalm_planner.conftest import line_candidate
from tests.kalm_planner.test_scene import looking_down
from tests.processes import running
from tests.ros_harness import wait_for

pytestmark = pytest.mark.graph
ROOT = Path(__file__).resolve().parents[2]
REACHABLE = line_candidate([0.5, 0.3, 0.2], [0.5, 0.3, 0.1])
UNREACHABLE = line_candidate([0.9, 0.0, 1.15], [0.95, 0.0, 1.15])


@pytest.fixture(scope="module")
def planner_process():
    command = [sys.executable, "-m", "kalm_planner.node", "--ros-args", "-p", "planning_time_limit:=0.5"]
    with running(command) as process:
        yield process


@pytest.fixture
def call(planner_process, ros):
    return functools.partial(ros.call, CheckFeasibility, "/kalm/check_feasibility", timeout=30.0,
                             appear_timeout=60.0)


def _request(candidates, names=FR3_JOINT_NAMES, positions=READY_POSE):
    messages = [TrajectoryCandidate(c.poses, c.gripper, score=1.0, frame_id="base") for c in candidates]
    state_names = [*names, "fr3_finger_joint1"]
    return CheckFeasibility.Request(candidates=candidates_to_msg(messages, frame_id="base"),
                                    start_state=data_to_joint_state(state_names, np.r_[positions, 0.04]))


def test_node_returns_the_first_feasible_candidate_and_markers(call, ros):
    markers: list[MarkerArray] = []
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    ros.node.create_subscription(MarkerArray, "/kalm/planner/markers", markers.append, qos)
    response = call(_request([UNREACHABLE, REACHABLE]))
    assert response.success, response.message
    assert response.chosen_index == 1
    assert list(response.rejection_codes) == [CheckFeasibility.Request.REASON_NO_IK,
                                              CheckFeasibility.Request.REASON_NONE]
    assert "out of reach" in response.rejection_reasons[0] and response.rejection_reasons[1] == ""
    approach = joint_trajectory_to_data(response.approach)
    execution = joint_trajectory_to_data(response.execution)
    assert approach.names == FR3_JOINT_NAMES and execution.names == FR3_JOINT_NAMES
    np.testing.assert_allclose(approach.positions[0], READY_POSE, atol=1e-12)
    np.testing.assert_allclose(approach.positions[-1], execution.positions[0], atol=1e-12)
    assert execution.positions.shape == (48, 7) and execution.velocities is not None
    assert len(response.execution_gripper) == 48
    assert wait_for(lambda: markers, timeout=10.0), "no markers published"
    strips = [m for m in markers[-1].markers if m.ns.startswith("kalm_planner/")]
    assert {m.ns for m in strips} == {"kalm_planner/approach", "kalm_planner/execution"}
    end = strips[[m.ns for m in strips].index("kalm_planner/execution")].points[-1]
    np.testing.assert_allclose([end.x, end.y, end.z], REACHABLE.poses[-1, :3, 3], atol=1e-3)


def test_wrong_joint_names_or_count_is_invalid_input(call):
    response = call(_request([REACHABLE, REACHABLE], names=FR3_JOINT_NAMES[:6], positions=READY_POSE[:6]))
    assert not response.success and response.chosen_index == -1
    assert list(response.rejection_codes) == [CheckFeasibility.Request.REASON_INVALID_INPUT] * 2
    assert "start_state.name: missing arm joint(s) ['fr3_joint7']" in response.message


def test_nan_pose_rejects_that_candidate_only(call):
    request = _request([REACHABLE, REACHABLE])
    request.candidates.candidates[0].poses[3].position.x = float("nan")
    response = call(request)
    assert response.success and response.chosen_index == 1
    assert response.rejection_codes[0] == CheckFeasibility.Request.REASON_INVALID_INPUT
    assert "candidates[0].poses[3]" in response.rejection_reasons[0]


def _block_depth(request, intrinsics: Intrinsics, keypoints=()):
    """16UC1 depth from 1 m above (0.5, 0): table at 1 m, a 12 cm block around (0.5, 0.3)."""
    rows, cols = np.mgrid[0:intrinsics.height, 0:intrinsics.width]
    x = 0.5 + (cols - intrinsics.cx) / intrinsics.fx * 0.88
    y = -(rows - intrinsics.cy) / intrinsics.fy * 0.88
    depth = np.full((intrinsics.height, intrinsics.width), 1.0, np.float32)
    depth[(np.abs(x - 0.5) < 0.05) & (np.abs(y - 0.3) < 0.05)] = 0.88
    request.depth = metres_to_depth_image(depth, "16UC1")
    request.camera_info = intrinsics_to_camera_info(intrinsics)
    request.camera_pose = matrix_to_pose(looking_down(1.0))
    request.keypoint_positions = [Point(x=k[0], y=k[1], z=k[2]) for k in keypoints]
    return request


def test_depth_scene_blocks_until_the_keypoint_region_is_excluded(call):
    intrinsics = Intrinsics(width=160, height=120, fx=100.0, fy=100.0, cx=79.5, cy=59.5)
    touches_block = line_candidate([0.5, 0.3, 0.135], [0.5, 0.3, 0.125])
    blocked = call(_block_depth(_request([touches_block]), intrinsics))
    assert not blocked.success
    assert blocked.rejection_codes[0] == CheckFeasibility.Request.REASON_COLLISION
    assert "scene" in blocked.rejection_reasons[0]
    allowed = call(_block_depth(_request([touches_block]), intrinsics, keypoints=[(0.5, 0.3, 0.12)]))
    assert allowed.success, list(allowed.rejection_reasons)


def test_bad_depth_is_a_clear_error(call):
    intrinsics = Intrinsics(width=160, height=120, fx=100.0, fy=100.0, cx=79.5, cy=59.5)
    request = _block_depth(_request([REACHABLE]), intrinsics)
    request.depth.data = bytes(len(request.depth.data))  # every pixel 0 mm: no return
    response = call(request)
    assert not response.success and "depth: no valid pixel" in response.message
    request = _block_depth(_request([REACHABLE]), intrinsics)
    request.camera_info.width = 320
    response = call(request)
    assert not response.success and "camera_info says 320x120" in response.message


@pytest.mark.parametrize(("parameter", "value"), [("planning_time_limit", "-1.0"), ("planning_time_limit", "1e9"),
                                                  ("planning_time_limit", ".nan"), ("request_time_limit", "-1.0")])
def test_out_of_range_time_limit_parameter_stops_the_node_with_one_line(parameter, value):
    result = subprocess.run([sys.executable, "-m", "kalm_planner.node", "--ros-args", "-p", f"{parameter}:={value}"],
                            cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stdout + result.stderr
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert f"parameter {parameter} must be a finite number of seconds in (0, 60], got" in result.stderr


@pytest.mark.parametrize("limit", [-1.0, 1e9, float("nan")])
def test_out_of_range_request_time_limit_is_a_clear_answer(call, limit):
    request = _request([REACHABLE])
    request.planning_time_limit = limit
    response = call(request)
    assert not response.success and response.chosen_index == -1
    assert list(response.rejection_codes) == [CheckFeasibility.Request.REASON_INVALID_INPUT]
    assert "request planning_time_limit must be a finite number of seconds in (0, 60]" in response.message
    assert call(_request([REACHABLE])).success  # the node answers the next good request


def test_keypoint_far_outside_the_workspace_is_refused_naming_it(call):
    request = _request([REACHABLE])
    request.keypoint_positions = [Point(x=0.5, y=0.3, z=0.12), Point(x=1e6, y=0.0, z=0.0)]
    response = call(request)
    assert not response.success
    assert "keypoint_positions: keypoint 1 at (1e+06, 0, 0) m is outside the workspace" in response.message


@pytest.mark.parametrize(("parameter", "value", "message"), [
    ("planning_seed", "0", "parameter planning_seed must be an integer in [1, 4294967295], got 0"),
    ("velocity_scale", "0.95", "timing velocity_scale 0.95 exceeds the bridges' velocity_fraction 0.9")])
def test_a_seed_or_limits_the_bridges_would_not_accept_stop_the_node_with_one_line(parameter, value, message):
    result = subprocess.run([sys.executable, "-m", "kalm_planner.node", "--ros-args", "-p", f"{parameter}:={value}"],
                            cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stdout + result.stderr
    assert result.stderr.count("\n") == 1 and message in result.stderr
