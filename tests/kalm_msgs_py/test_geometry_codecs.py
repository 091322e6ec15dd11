import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from kalm_msgs_py import MessageFormatError
from kalm_msgs_py.camera import Intrinsics, camera_info_to_intrinsics, intrinsics_to_camera_info
from kalm_msgs_py.joints import data_to_joint_state, joint_state_to_data
from kalm_msgs_py.pointcloud import cloud_to_points, points_to_cloud
from kalm_msgs_py.poses import (
    matrices_to_path,
    matrices_to_pose_array,
    matrix_to_pose,
    path_to_matrices,
    pose_array_to_matrices,
    pose_to_matrix,
    xyz_quaternion_to_matrix,
)
from kalm_msgs_py.trajectory import (
    JointTrajectoryData,
    data_to_joint_trajectory,
    joint_trajectory_to_data,
    make_trajectory,
)


def _random_transforms(count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    transforms = np.tile(np.eye(4), (count, 1, 1))
    transforms[:, :3, :3] = Rotation.random(count, random_state=seed).as_matrix()
    transforms[:, :3, 3] = rng.uniform(-2, 2, size=(count, 3))
    return transforms


@settings(max_examples=25, deadline=None)
@given(count=st.integers(0, 12), seed=st.integers(0, 10_000))
def test_pose_array_and_path_round_trip(count, seed):
    transforms = _random_transforms(count, seed)
    for encoded in (pose_array_to_matrices(matrices_to_pose_array(transforms, "base")),
                    path_to_matrices(matrices_to_path(transforms, "base"))):
        assert encoded.shape == (count, 4, 4)
        np.testing.assert_allclose(encoded, transforms, atol=1e-12)


def test_pose_rejects_non_rigid_and_nan():
    scaled = np.diag([2.0, 1.0, 1.0, 1.0])
    with pytest.raises(MessageFormatError, match="matrix: is not a rigid transform"):
        matrix_to_pose(scaled)
    pose = matrix_to_pose(np.eye(4))
    pose.position.x = float("nan")
    with pytest.raises(MessageFormatError, match="pose: contains NaN"):
        pose_to_matrix(pose)
    pose = matrix_to_pose(np.eye(4))
    pose.orientation.w = 3.0
    with pytest.raises(MessageFormatError, match="pose.orientation"):
        pose_to_matrix(pose)


def test_xyz_quaternion_values_to_a_pose_and_their_errors():
    rotation = Rotation.from_euler("xyz", [0.3, -0.2, 1.1])
    values = [0.1, -0.2, 0.9, *(2.0 * rotation.as_quat())]  # an unnormalised quaternion is normalised
    matrix = xyz_quaternion_to_matrix(values, "camera_pose")
    assert np.allclose(matrix[:3, :3], rotation.as_matrix()) and np.allclose(matrix[:3, 3], values[:3])
    for bad in ([1.0, 2.0], [0.0] * 7, [0.0, 0.0, float("nan"), 0.0, 0.0, 0.0, 1.0]):
        with pytest.raises(MessageFormatError, match="camera_pose: expected x y z qx qy qz qw"):
            xyz_quaternion_to_matrix(bad, "camera_pose")


def test_a_bad_pose_in_a_stack_is_named_by_its_index():
    transforms = _random_transforms(5, 1)
    transforms[3, 0, 0] = 2.0
    with pytest.raises(MessageFormatError, match=r"matrices\[3\]: is not a rigid transform"):
        matrices_to_pose_array(transforms)
    transforms = _random_transforms(5, 1)
    transforms[2, 1, 3] = float("nan")
    with pytest.raises(MessageFormatError, match=r"matrices\[2\]: contains NaN"):
        matrices_to_path(transforms)
    array = matrices_to_pose_array(_random_transforms(4, 2))
    array.poses[1].orientation.w = 3.0
    with pytest.raises(MessageFormatError, match=r"pose_array.poses\[1\].orientation"):
        pose_array_to_matrices(array)


def test_camera_info_round_trip_and_bad_k():
    intrinsics = Intrinsics(width=640, height=480, fx=610.5, fy=611.25, cx=320.1, cy=239.7)
    msg = intrinsics_to_camera_info(intrinsics, "camera_color_optical_frame")
    assert camera_info_to_intrinsics(msg) == intrinsics
    msg.k = [0.0] * 9
    with pytest.raises(MessageFormatError, match="camera_info.k"):
        camera_info_to_intrinsics(msg)


@settings(max_examples=25, deadline=None)
@given(points=st.integers(0, 50), features=st.integers(0, 9), seed=st.integers(0, 1000))
def test_point_cloud_with_features_round_trip(points, features, seed):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(points, 3)).astype(np.float32)
    feats = rng.normal(size=(points, features)).astype(np.float32) if features else None
    xyz_out, feats_out, names = cloud_to_points(points_to_cloud(xyz, feats, frame_id="world"))
    np.testing.assert_array_equal(xyz_out, xyz)
    assert names == [f"f{i}" for i in range(features)]
    np.testing.assert_array_equal(feats_out, feats if feats is not None else np.zeros((points, 0), np.float32))


def test_point_cloud_bad_data_is_named():
    msg = points_to_cloud(np.zeros((4, 3), np.float32))
    msg.data = bytes(msg.data)[:-4]
    with pytest.raises(MessageFormatError, match="cloud.data"):
        cloud_to_points(msg)


def test_joint_state_reorders_and_validates():
    msg = data_to_joint_state(["b", "a", "c"], [2.0, 1.0, 3.0], velocity=[0.2, 0.1, 0.3])
    data = joint_state_to_data(msg)
    np.testing.assert_array_equal(data.positions_for(["a", "b", "c"]), [1.0, 2.0, 3.0])
    with pytest.raises(MessageFormatError, match=r"missing joint\(s\) \['d'\]"):
        data.positions_for(["a", "d"])
    msg.velocity = [0.0]
    with pytest.raises(MessageFormatError, match="joint_state.velocity"):
        joint_state_to_data(msg)


@settings(max_examples=20, deadline=None)
@given(points=st.integers(1, 30), joints=st.integers(1, 8), seed=st.integers(0, 1000))
def test_joint_trajectory_round_trip(points, joints, seed):
    rng = np.random.default_rng(seed)
    names = tuple(f"fr3_joint{i + 1}" for i in range(joints))
    times = np.cumsum(rng.integers(1, 10**6, size=points)) * 1e-6  # whole microseconds: exact in ns
    data = JointTrajectoryData(names, rng.normal(size=(points, joints)), times, rng.normal(size=(points, joints)))
    back = joint_trajectory_to_data(data_to_joint_trajectory(data))
    assert back.names == names
    np.testing.assert_array_equal(back.positions, data.positions)
    np.testing.assert_allclose(back.times, data.times, atol=1e-9)
    np.testing.assert_array_equal(back.velocities, data.velocities)
    assert back.accelerations is None


def test_joint_trajectory_rejects_bad_times_and_nan():
    with pytest.raises(MessageFormatError, match=r"points\[2\].time_from_start"):
        make_trajectory(["j"], [[0.0], [1.0], [2.0]], [0.0, 1.0, 1.0])
    with pytest.raises(MessageFormatError, match="NaN"):
        make_trajectory(["j"], [[np.nan]], [0.0])
    msg = data_to_joint_trajectory(make_trajectory(["j1", "j2"], [[0.0, 0.0]], [0.1]))
    msg.points[0].positions = [1.0]
    with pytest.raises(MessageFormatError, match=r"trajectory.points\[0\].positions"):
        joint_trajectory_to_data(msg)
