"""Depth image -> obstacle points: back-projection, crop, support surface, robot body and keypoint regions."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from kalm_planner.description import READY_POSE
from kalm_planner.scene import SceneSettings, depth_to_points, robot_body_mask, scene_obstacle_points


@dataclass(frozen=True)
class Intrinsics:
    fx: float = 100.0
    fy: float = 100.0
    cx: float = 31.5
    cy: float = 23.5


def looking_down(height: float, x: float = 0.5) -> np.ndarray:
    """Optical frame above (x, 0) looking straight down (image x along base -y... any right-handed frame)."""
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
    pose[:3, 3] = [x, 0.0, height]
    return pose


def test_flat_depth_back_projects_onto_a_plane():
    depth = np.full((48, 64), 0.8, np.float32)
    depth[0, 0] = np.nan
    points = depth_to_points(depth, Intrinsics(), looking_down(1.0))
    assert len(points) == 48 * 64 - 1
    np.testing.assert_allclose(points[:, 2], 0.2, atol=1e-6)
    # the principal point maps to the point straight below the camera
    centre = depth_to_points(np.full((1, 1), 0.8, np.float32), Intrinsics(cx=0.0, cy=0.0), looking_down(1.0))
    np.testing.assert_allclose(centre[0], [0.5, 0.0, 0.2], atol=1e-9)


def test_empty_or_malformed_depth_is_a_clear_error():
    with pytest.raises(ValueError, match=r"depth: expected a non-empty \(H, W\) image"):
        depth_to_points(np.zeros((0, 0), np.float32), Intrinsics(), np.eye(4))
    with pytest.raises(ValueError, match="camera_pose"):
        depth_to_points(np.ones((4, 4), np.float32), Intrinsics(), np.full((4, 4), np.nan))


def test_support_surface_crop_and_keypoint_regions_are_removed():
    table = np.stack(np.meshgrid(np.linspace(0.3, 0.7, 21), np.linspace(-0.2, 0.2, 21), [0.002]), -1)
    block = np.stack(np.meshgrid(np.linspace(0.45, 0.55, 6), np.linspace(-0.05, 0.05, 6),
                                 np.linspace(0.02, 0.12, 6)), -1)
    far_away = np.array([[3.0, 0.0, 0.5]])
    points = np.concatenate([table.reshape(-1, 3), block.reshape(-1, 3), far_away])
    settings = SceneSettings(resolution=0.01)
    kept = scene_obstacle_points(points, settings)
    assert len(kept) > 0 and kept[:, 2].min() > 0.01  # no table points
    assert kept[:, 0].max() < 1.2  # cropped
    whole_block = SceneSettings(resolution=0.01, keypoint_margin=0.1)
    excluded = scene_obstacle_points(points, whole_block, keypoints=np.array([[0.5, 0.0, 0.07]]))
    assert len(excluded) == 0  # every block point lies within 10 cm of the keypoint
    partly = scene_obstacle_points(points, SceneSettings(resolution=0.01, keypoint_margin=0.03),
                                   keypoints=np.array([[0.5, 0.0, 0.12]]))
    assert 0 < len(partly) < len(kept)
    assert np.linalg.norm(partly - [0.5, 0.0, 0.12], axis=1).min() > 0.03


def test_robot_body_points_are_not_obstacles(franka):
    rng = np.random.default_rng(0)
    hand = franka.frame_pose("panda_hand", READY_POSE)[:3, 3]
    near_hand = hand + rng.normal(0.0, 0.02, size=(200, 3))
    far = np.array([[0.6, 0.5, 0.3], [0.2, -0.6, 0.1]])
    mask = robot_body_mask(franka, READY_POSE, np.concatenate([near_hand, far]), margin=0.02)
    assert mask[:200].all() and not mask[200:].any()


def test_space_the_arm_hides_from_the_camera_is_occupied(franka):
    camera = np.array([1.5, 0.0, 0.8])
    hand = franka.frame_pose("panda_hand", READY_POSE)[:3, 3]
    towards = (hand - camera) / np.linalg.norm(hand - camera)
    visible_surface = hand - 0.05 * towards  # where the camera ray meets the hand
    settings = SceneSettings(resolution=0.01, robot_shadow_depth=0.2, robot_margin=0.03)  # the geometry above
    points = scene_obstacle_points(visible_surface[None], settings, franka, READY_POSE, camera_origin=camera)
    assert len(points) > 0
    # all of the shadow lies behind the hand along the ray, clear of the robot body
    along = (points - camera) @ towards
    assert np.all(along > np.linalg.norm(visible_surface - camera))
    assert not robot_body_mask(franka, READY_POSE, points, settings.robot_margin).any()
    without = scene_obstacle_points(visible_surface[None], SceneSettings(resolution=0.01, robot_shadow_depth=0.0,
                                                                         robot_margin=0.03),
                                    franka, READY_POSE, camera_origin=camera)
    assert len(without) == 0
