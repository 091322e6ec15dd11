"""phi (per-pixel matching with the local group check) on synthetic scenes with a known transform."""

import numpy as np

from kalm_perception.correspondence import PhiConfig, make_queries, phi
from kalm_perception.features import DescriptorMap, ImageFeatures, geometric_features
from kalm_perception.geometry import transform_points
from tests.kalm_perception.perception_scenes import descriptor_field, object_pose, orbit, render


def features_of(frame, field):
    return ImageFeatures(DescriptorMap(np.ascontiguousarray(field.transpose(2, 0, 1)).astype(np.float32),
                                       frame.shape), geometric_features(frame, voxel=0.004, fpfh_radius=0.02))


def object_pixels(local, count, rng):
    v, u = np.nonzero(np.isfinite(local).all(axis=2))
    pick = rng.choice(len(u), size=count, replace=False)
    return np.stack([u[pick], v[pick]], axis=1)


def test_phi_recovers_points_under_a_known_transform():
    pose_a, pose_b = object_pose(0), object_pose(25, (0.05, -0.03))
    frame_a, local_a = render(orbit(-60, 45), pose_a, name="a")
    frame_b, local_b = render(orbit(-45, 50), pose_b, name="b")
    features_a = features_of(frame_a, descriptor_field(local_a))
    features_b = features_of(frame_b, descriptor_field(local_b))
    pixels = object_pixels(local_a, 12, np.random.default_rng(1))
    queries = make_queries(frame_a, features_a, pixels, PhiConfig(pixel_stride=1))
    matches = phi(queries, frame_b, features_b, config=PhiConfig(pixel_stride=1))
    truth = transform_points(pose_b @ np.linalg.inv(pose_a), np.array([q.position for q in queries]))
    errors = [np.linalg.norm(m.position - t) for m, t in zip(matches, truth, strict=True) if m.found]
    assert len(errors) >= 10
    assert np.median(errors) < 0.01


def test_group_check_rejects_a_repeated_texture_decoy():
    pose = object_pose(0)
    frame_a, local_a = render(orbit(-60, 45), pose, name="a")
    frame_b, local_b = render(orbit(-50, 45), pose, name="b")
    field_a, field_b = descriptor_field(local_a), descriptor_field(local_b)
    # The keypoint: a point on the green box's front face. The decoy: the same descriptor 8 cm along x.
    key_local, decoy_local = np.array([-0.04, -0.05, 0.05]), np.array([0.04, -0.05, 0.05])
    near_a = np.linalg.norm(np.nan_to_num(local_a, nan=9) - key_local, axis=2)
    v, u = np.unravel_index(np.argmin(near_a), near_a.shape)
    descriptor = field_a[v, u]
    distance_b = lambda p: np.linalg.norm(np.nan_to_num(local_b, nan=9) - p, axis=2)  # noqa: E731
    field_b[distance_b(decoy_local) < 0.006] = descriptor          # repeated texture
    field_b[distance_b(key_local) < 0.006] *= -1.0                  # the true spot looks different in view b
    features_a, features_b = features_of(frame_a, field_a), features_of(frame_b, field_b)
    queries = make_queries(frame_a, features_a, np.array([[u, v]]), PhiConfig(pixel_stride=1))
    decoy_world = transform_points(pose, decoy_local)

    lone = make_queries(frame_a, features_a, np.array([[u, v]]), PhiConfig(pixel_stride=1, neighbours=0))
    without_check = phi(lone, frame_b, features_b, config=PhiConfig(pixel_stride=1))[0]
    assert without_check.found and np.linalg.norm(without_check.position - decoy_world) < 0.01

    with_check = phi(queries, frame_b, features_b, config=PhiConfig(pixel_stride=1))[0]
    assert not with_check.found
    assert "local group disagrees" in with_check.reason


def test_region_discount_prefers_the_proposed_region():
    pose = object_pose(0)
    frame_a, local_a = render(orbit(-60, 45), pose, name="a")
    frame_b, local_b = render(orbit(-60, 45), pose, name="b")
    field = descriptor_field(local_a)
    features_a, features_b = features_of(frame_a, field), features_of(frame_b, field)
    pixel = object_pixels(local_a, 1, np.random.default_rng(3))
    queries = make_queries(frame_a, features_a, pixel, PhiConfig(pixel_stride=1, neighbours=0))
    region = np.zeros(frame_b.shape, dtype=bool)  # the true spot lies outside the proposed region
    inside = phi(queries, frame_b, features_b, config=PhiConfig(pixel_stride=1, neighbours=0))[0]
    outside = phi(queries, frame_b, features_b, region=region, config=PhiConfig(pixel_stride=1, neighbours=0))[0]
    assert np.allclose(inside.position, outside.position)
    assert outside.score < inside.score
