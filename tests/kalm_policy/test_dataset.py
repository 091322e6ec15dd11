"""Dataset transforms: keypoint frames, 6-D rotations, resampling, segmentation, augmentation, bad demos."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kalm_policy.dataset import (
    Augmentation,
    DemoRecord,
    augment_batch,
    build_dataset,
    decode_poses,
    encode_poses,
    execution_segment,
    execution_start,
    fit_frame,
    fit_reference,
    resample,
    rotation_from_6d,
    rotation_to_6d,
    transform_points,
    transform_poses,
    yaw_matrix,
)

RNG = np.random.default_rng(7)
LAYOUT = np.array([[0.0, -0.16, 0.0], [-0.05, -0.16, 0.0], [0.05, -0.16, 0.0], [0.0, -0.09, 0.06],
                   [-0.11, -0.1, 0.17], [0.11, -0.1, 0.17]])


def rigid(yaw: float, translation) -> np.ndarray:
    transform = np.eye(4)
    transform[:3, :3] = yaw_matrix(yaw)
    transform[:3, 3] = translation
    return transform


def random_poses(count: int) -> np.ndarray:
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, :3, :3] = Rotation.random(count, random_state=1).as_matrix()
    poses[:, :3, 3] = RNG.normal(0, 0.3, (count, 3))
    return poses


def approach_demo(name: str = "demo", yaw: float = 0.0, offset=(0.0, 0.8, 0.0)) -> DemoRecord:
    """A hand that comes down to the handle keypoint from 40 cm away and pulls it 15 cm, in object frame."""
    t = np.linspace(0, 1, 60)
    local = np.concatenate([np.stack([np.zeros(40), -0.16 - 0.3 * (1 - t[:40] / t[39]), 0.1 * (1 - t[:40] / t[39])], 1),
                            np.stack([np.zeros(20), np.linspace(-0.16, -0.31, 20), np.zeros(20)], 1)])
    world = rigid(yaw, offset)
    poses = np.tile(np.eye(4), (len(local), 1, 1))
    poses[:, :3, :3] = world[:3, :3]
    poses[:, :3, 3] = transform_points(world, local)
    gripper = np.r_[np.ones(40), np.zeros(20)]
    return DemoRecord(poses, gripper, transform_points(world, LAYOUT), name=name)


@pytest.mark.parametrize("mode", ["world", "centroid", "local"])
def test_frame_round_trip_is_exact(mode):
    keypoints = transform_points(rigid(0.3, [0.1, 0.7, 0.0]), LAYOUT)
    frame = fit_frame(keypoints, np.ones(len(LAYOUT), bool), LAYOUT - LAYOUT.mean(0), mode)
    poses = random_poses(20)
    back = transform_poses(frame, transform_poses(np.linalg.inv(frame), poses))
    np.testing.assert_allclose(back, poses, atol=1e-12)
    np.testing.assert_allclose(transform_points(frame, transform_points(np.linalg.inv(frame), keypoints)), keypoints,
                               atol=1e-12)


def test_local_frame_follows_the_object_and_centroid_frame_only_its_position():
    reference = LAYOUT - LAYOUT.mean(0)
    found = np.ones(len(LAYOUT), bool)
    motion = rigid(0.4, [0.2, -0.1, 0.05])
    moved = transform_points(motion, LAYOUT)
    base_local, moved_local = (fit_frame(k, found, reference, "local") for k in (LAYOUT, moved))
    np.testing.assert_allclose(moved_local, motion @ base_local, atol=1e-12)
    centroid = fit_frame(moved, found, reference, "centroid")
    np.testing.assert_allclose(centroid[:3, :3], np.eye(3))
    np.testing.assert_allclose(centroid[:3, 3], moved.mean(0), atol=1e-12)


def test_local_frame_survives_a_missing_keypoint():
    reference = LAYOUT - LAYOUT.mean(0)
    motion = rigid(-0.3, [0.05, 0.8, 0.0])
    found = np.ones(len(LAYOUT), bool)
    found[4] = False
    frame = fit_frame(transform_points(motion, LAYOUT), found, reference, "local")
    np.testing.assert_allclose(frame, motion @ rigid(0.0, LAYOUT.mean(0)), atol=1e-12)


def test_reference_layout_is_recovered_from_moved_copies():
    sets = [transform_points(rigid(yaw, [x, 0.8, 0.0]), LAYOUT) for yaw, x in [(-0.4, 0.1), (0.0, 0.0), (0.3, -0.1)]]
    reference = fit_reference(sets, [np.ones(len(LAYOUT), bool)] * 3, "local")
    aligned = transform_points(np.linalg.inv(fit_frame(sets[0], np.ones(6, bool), reference, "local")), sets[0])
    np.testing.assert_allclose(aligned, reference, atol=1e-9)
    distances = lambda p: np.linalg.norm(p[:, None] - p[None], axis=-1)  # noqa: E731
    np.testing.assert_allclose(distances(reference), distances(LAYOUT), atol=1e-9)


def test_rotation_6d_round_trip():
    rotations = Rotation.random(200, random_state=3).as_matrix()
    six = rotation_to_6d(rotations)
    assert six.shape == (200, 6)
    np.testing.assert_allclose(rotation_from_6d(six), rotations, atol=1e-12)


def test_rotation_from_noisy_6d_is_a_rotation():
    six = rotation_to_6d(Rotation.random(50, random_state=4).as_matrix()) + RNG.normal(0, 0.2, (50, 6))
    rotations = rotation_from_6d(six)
    np.testing.assert_allclose(rotations @ rotations.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (50, 3, 3)),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-12)


def test_pose_encoding_round_trip():
    poses, gripper = random_poses(48), RNG.random(48)
    encoded = encode_poses(poses, gripper)
    assert encoded.shape == (48, 10)
    decoded, decoded_gripper = decode_poses(encoded)
    np.testing.assert_allclose(decoded, poses, atol=1e-12)
    np.testing.assert_allclose(decoded_gripper, gripper)


def test_decoding_nan_is_a_clear_error():
    encoded = encode_poses(random_poses(4), np.ones(4))
    encoded[2, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        decode_poses(encoded)


def test_resampling_keeps_endpoints_and_stays_on_so3():
    poses, gripper = random_poses(37), RNG.random(37)
    out, out_gripper = resample(poses, gripper, 48)
    assert out.shape == (48, 4, 4) and out_gripper.shape == (48,)
    np.testing.assert_allclose(out[0], poses[0], atol=1e-12)
    np.testing.assert_allclose(out[-1], poses[-1], atol=1e-12)
    assert out_gripper[0] == gripper[0] and out_gripper[-1] == gripper[-1]
    identity = np.broadcast_to(np.eye(3), (48, 3, 3))
    np.testing.assert_allclose(out[:, :3, :3] @ out[:, :3, :3].transpose(0, 2, 1), identity, atol=1e-9)


def test_resampling_a_straight_constant_speed_line_stays_on_it():
    poses = np.tile(np.eye(4), (10, 1, 1))
    poses[:, :3, 3] = np.linspace([0, 0, 0], [0.9, 0.0, 0.0], 10)
    poses[:, :3, :3] = Rotation.from_euler("z", np.linspace(0, 0.9, 10)[:, None]).as_matrix()
    out, _ = resample(poses, np.ones(10), 19)
    np.testing.assert_allclose(out[:, :3, 3], np.linspace([0, 0, 0], [0.9, 0, 0], 19), atol=1e-12)
    np.testing.assert_allclose(Rotation.from_matrix(out[:, :3, :3]).as_euler("xyz")[:, 2], np.linspace(0, 0.9, 19),
                               atol=1e-12)


def test_split_by_distance_and_by_explicit_index():
    demo = approach_demo()
    distances = np.linalg.norm(demo.ee_poses[:, None, :3, 3] - demo.keypoints[None], axis=-1).min(1)
    start = execution_start(demo.ee_poses[:, :3, 3], demo.keypoints, 0.1)
    assert distances[start] <= 0.1 < distances[start - 1]
    poses, gripper = execution_segment(demo, 0.1)
    np.testing.assert_array_equal(poses, demo.ee_poses[start:])
    demo.split_index = 12
    assert len(execution_segment(demo, 0.1)[0]) == len(demo.ee_poses) - 12
    with pytest.raises(ValueError, match="never comes within 0.001 m"):
        execution_start(demo.ee_poses[:, :3, 3] + 1.0, demo.keypoints, 0.001)


def test_dataset_in_local_frame_makes_rotated_demos_identical():
    demos = [approach_demo("a", 0.0, (0.0, 0.8, 0.0)), approach_demo("b", 0.4, (0.1, 0.75, 0.02))]
    local = build_dataset(demos, "local", 0.1)
    np.testing.assert_allclose(local.samples[0].trajectory, local.samples[1].trajectory, atol=1e-9)
    np.testing.assert_allclose(local.samples[0].keypoints, local.samples[1].keypoints, atol=1e-9)
    centroid = build_dataset(demos, "centroid", 0.1)
    assert np.abs(centroid.samples[0].trajectory - centroid.samples[1].trajectory).max() > 0.01


def test_augmentation_moves_trajectory_and_keypoints_together():
    dataset = build_dataset([approach_demo("a"), approach_demo("b", 0.2)], "centroid", 0.1)
    trajectories, keypoints = dataset.arrays()
    clean = Augmentation(noise_fraction=0.0, dropout=0.0)
    out_trajectories, out_keypoints = augment_batch(trajectories, keypoints, np.random.default_rng(0), clean)
    assert np.abs(out_trajectories - trajectories).max() > 1e-3  # it did rotate
    before = np.linalg.norm(trajectories[:, :, None, :3] - keypoints[:, None, :, :3], axis=-1)
    after = np.linalg.norm(out_trajectories[:, :, None, :3] - out_keypoints[:, None, :, :3], axis=-1)
    np.testing.assert_allclose(after, before, atol=1e-5)


def test_augmentation_dropout_keeps_one_keypoint():
    dataset = build_dataset([approach_demo("a")], "local", 0.1)
    trajectories, keypoints = dataset.arrays()
    batch = np.repeat(keypoints, 200, axis=0)
    _, out = augment_batch(np.repeat(trajectories, 200, axis=0), batch, np.random.default_rng(1),
                           Augmentation(dropout=0.95))
    found = out[..., -1] > 0.5
    assert found.sum(1).min() == 1 and (~found).any()
    np.testing.assert_array_equal(out[~found], 0.0)


def test_nan_poses_are_a_clear_error():
    demo = approach_demo()
    poses = demo.ee_poses.copy()
    poses[5, 0, 3] = np.nan
    with pytest.raises(ValueError, match=r"demo 'bad': ee_poses contains NaN or inf \(first at index \[5, 0, 3\]\)"):
        DemoRecord(poses, demo.gripper, demo.keypoints, name="bad")
