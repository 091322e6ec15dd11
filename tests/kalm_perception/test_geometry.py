import numpy as np
import pytest

from kalm_perception.geometry import (
    FrameError,
    RGBDFrame,
    backproject,
    farthest_points,
    invert,
    project,
    seen_at,
    transform_points,
    world_to_pixels,
)
from tests.kalm_perception.perception_scenes import K, object_pose, orbit, render


def test_backproject_then_project_returns_the_pixels():
    depth = np.full((4, 5), 2.0, dtype=np.float32)
    points = backproject(depth, K).reshape(-1, 3)
    v, u = np.indices(depth.shape)
    assert np.allclose(project(points, K), np.stack([u.ravel(), v.ravel()], axis=1), atol=1e-4)


def test_world_points_project_back_into_the_rendered_frame():
    frame, _ = render(orbit(30, 40), object_pose())
    points = frame.points_world()
    v, u = np.nonzero(frame.valid)
    uv = world_to_pixels(frame, points[v, u])
    assert np.allclose(uv, np.stack([u, v], axis=1), atol=1e-3)


def test_world_points_of_a_mask_are_the_whole_images_at_those_pixels():
    frame, _ = render(orbit(30, 40), object_pose())
    mask = frame.valid & (frame.depth < np.nanmedian(frame.depth[frame.valid]))
    assert 0 < mask.sum() < frame.valid.sum()
    assert np.allclose(frame.world_points_at(mask), frame.points_world()[mask], rtol=0, atol=1e-12)


def test_seen_at_tells_a_surface_from_free_space_and_from_what_it_cannot_see():
    """A wall 2 m in front of the camera: a point on it is a surface, one 1 m in front of it is free space (the
    camera sees past it), one behind it or out of view is neither."""
    depth = np.full((48, 64), 2.0, dtype=np.float32)
    depth[:, :8] = np.nan  # no depth in the left columns
    frame = RGBDFrame(np.zeros((48, 64, 3), np.uint8), depth, K, np.eye(4))
    on_wall = backproject(depth, K, np.array([[32, 24]]))[0]
    points = np.array([on_wall, on_wall / 2, on_wall * 1.5, [0.0, 0.0, -1.0],
                       backproject(np.full((48, 64), 2.0, np.float32), K, np.array([[2, 24]]))[0]])
    surface, free = seen_at(frame, points, 0.015)
    assert surface.tolist() == [True, False, False, False, False]
    assert free.tolist() == [False, True, False, False, False]


def test_invert_is_the_inverse():
    T = orbit(10, 60)
    assert np.allclose(invert(T) @ T, np.eye(4))
    assert np.allclose(transform_points(invert(T), transform_points(T, np.ones((2, 3)))), 1.0)


@pytest.mark.parametrize("depth, message", [
    (np.zeros((4, 5), np.float32), "no valid pixel"),
    (np.full((4, 5), np.nan, np.float32), "no valid pixel"),
    (np.ones((3, 5), np.float32), "differ in size"),
])
def test_bad_frames_are_named_errors(depth, message):
    with pytest.raises(FrameError, match=message):
        RGBDFrame(np.zeros((4, 5, 3), np.uint8), depth, K, name="cam")


def test_farthest_points_returns_input_indices_spread_apart():
    rng = np.random.default_rng(0)
    points = rng.uniform(size=(500, 3))
    index = farthest_points(points, 10)
    assert len(set(index.tolist())) == 10
    chosen = points[index]
    gaps = np.linalg.norm(chosen[:, None] - chosen[None], axis=2) + np.eye(10) * 9
    assert gaps.min() > 0.2  # random picks of 10 from 500 in a unit cube are almost never this spread
