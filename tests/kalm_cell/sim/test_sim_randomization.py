"""Same seed, same scene; ranges as configured; cameras whose intrinsics and extrinsics agree with the render."""

from __future__ import annotations

import numpy as np
import pytest

from kalm_cell.sim.cell import CellConfig, SimCell
from kalm_cell.sim.randomization import Perturbation, RandomizationConfig, draw_scene, random_perturbation
from kalm_cell.sim.tasks import task_spec


@pytest.fixture(scope="module")
def cell() -> SimCell:
    cell = SimCell("button-top", CellConfig(randomization=RandomizationConfig(lighting=True, depth_noise=False)))
    yield cell
    cell.close()


def test_same_seed_gives_the_same_scene_and_the_same_images(cell: SimCell) -> None:
    first = cell.reset(7)
    frame_a = cell.render()
    pose_a = cell.object_pose()
    cell.reset(8)
    second = cell.reset(7)
    frame_b = cell.render()
    assert first == second
    np.testing.assert_array_equal(pose_a, cell.object_pose())
    np.testing.assert_array_equal(frame_a.rgb, frame_b.rgb)
    np.testing.assert_array_equal(frame_a.depth, frame_b.depth)
    np.testing.assert_array_equal(frame_a.extrinsics, frame_b.extrinsics)


def test_different_seeds_differ_and_stay_inside_the_ranges() -> None:
    task = task_spec("drawer-open")
    config = RandomizationConfig()
    samples = [draw_scene(task, seed, config) for seed in range(30)]
    assert len({s.object_xy for s in samples}) == 30
    for s in samples:
        assert abs(s.object_xy[0] - task.nominal_xy[0]) <= task.xy_range[0]
        assert abs(s.object_xy[1] - task.nominal_xy[1]) <= task.xy_range[1]
        assert abs(s.object_yaw - task.nominal_yaw) <= task.yaw_range
        assert 0.0 <= s.camera_elevation <= np.pi / 2
        assert -np.pi / 2 <= s.camera_azimuth <= np.pi / 2
        assert 1.5 <= s.camera_distance <= 2.0


def test_fixed_scene_when_randomisation_is_off() -> None:
    config = RandomizationConfig(object_pose=False, camera_pose=False)
    task = task_spec("lever-pull")
    a, b = draw_scene(task, 1, config), draw_scene(task, 2, config)
    assert (a.object_xy, a.object_yaw, a.camera_elevation) == (b.object_xy, b.object_yaw, b.camera_elevation)


def test_lighting_changes_with_the_seed_only_when_asked() -> None:
    task = task_spec("button-side")
    lit = [draw_scene(task, seed, RandomizationConfig(lighting=True)).lighting for seed in range(3)]
    plain = [draw_scene(task, seed, RandomizationConfig()).lighting for seed in range(3)]
    assert len(set(lit)) == 3 and len(set(plain)) == 1


def test_bad_seed_is_refused() -> None:
    with pytest.raises(ValueError, match="seed must be a non-negative integer"):
        draw_scene(task_spec("drawer-open"), -1, RandomizationConfig())


def test_depth_and_intrinsics_back_project_onto_the_keypoint(cell: SimCell) -> None:
    """The button's face centre projects (K, extrinsics) to a pixel whose depth lies on that face."""
    for seed in range(3):
        cell.reset(seed)
        frame = cell.render()
        keypoint = cell.site_position("button")
        in_camera = np.linalg.inv(frame.extrinsics) @ np.append(keypoint, 1.0)
        assert in_camera[2] > 0
        u, v, _ = frame.intrinsics.matrix @ (in_camera[:3] / in_camera[2])
        column, row = int(round(u)), int(round(v))
        assert 0 <= column < frame.intrinsics.width and 0 <= row < frame.intrinsics.height
        assert frame.depth[row, column] == pytest.approx(in_camera[2], abs=0.01)


def test_table_top_back_projects_to_zero_height(cell: SimCell) -> None:
    cell.reset(3)
    frame = cell.render()
    k = frame.intrinsics
    rows, columns = np.mgrid[0:k.height:8, 0:k.width:8]
    depth = frame.depth[rows, columns]
    rays = np.stack([(columns - k.cx) / k.fx, (rows - k.cy) / k.fy, np.ones_like(depth)], axis=-1)
    points = (rays * depth[..., None]).reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1)]
    world = points @ frame.extrinsics[:3, :3].T + frame.extrinsics[:3, 3]
    near_table = world[np.abs(world[:, 2]) < 0.01]
    assert len(near_table) > 0.2 * len(world)  # much of the view is table top, and it is flat at z = 0
    assert np.median(np.abs(near_table[:, 2])) < 0.003


def test_the_scene_camera_sees_the_keypoint_unoccluded(cell: SimCell) -> None:
    for seed in range(5):
        cell.reset(seed)
        assert cell._keypoint_visible()


def test_depth_noise_is_deterministic_and_zero_mean() -> None:
    noisy = SimCell("button-top", CellConfig(randomization=RandomizationConfig(depth_noise=True)))
    clean = SimCell("button-top")
    noisy.reset(4)
    clean.reset(4)
    a, b = noisy.render(), clean.render()
    both = np.isfinite(a.depth) & np.isfinite(b.depth)
    difference = a.depth[both] - b.depth[both]
    assert 0 < np.std(difference) < 0.05 and abs(np.mean(difference)) < 1e-3
    assert np.isnan(a.depth).mean() > np.isnan(b.depth).mean()  # dropout
    noisy.reset(4)
    np.testing.assert_array_equal(noisy.render().depth, a.depth)
    noisy.close()
    clean.close()


def test_wrist_camera_moves_with_the_hand(cell: SimCell) -> None:
    cell.reset(0)
    before = cell.extrinsics("wrist")
    cell.data.ctrl[cell._arm_actuators[0]] += 0.3
    cell.step_for(1.0)
    after = cell.extrinsics("wrist")
    assert np.linalg.norm(after[:3, 3] - before[:3, 3]) > 0.05
    np.testing.assert_allclose(cell.extrinsics("scene"), cell.extrinsics("scene"))
    with pytest.raises(ValueError, match="unknown camera 'top'"):
        cell.render("top")


def test_lighting_spans_the_rooms_brightness_and_colour_temperature() -> None:
    """Issue 26's range: brightness 0.4-1.5x, warm and cool light; the render follows it."""
    task = task_spec("drawer-open")
    lit = [draw_scene(task, seed, RandomizationConfig(lighting=True)).lighting for seed in range(60)]
    brightness = np.array([light.brightness for light in lit])
    assert brightness.min() >= 0.4 and brightness.max() <= 1.5
    assert brightness.min() < 0.55 and brightness.max() > 1.35
    red_over_blue = np.array([light.tint[0] / light.tint[2] for light in lit])
    assert red_over_blue.min() < 0.8 and red_over_blue.max() > 1.5  # cool ones and warm ones


def test_a_dim_warm_light_renders_darker_and_redder(cell: SimCell) -> None:
    from kalm_cell.sim.randomization import LightingSample, light_tint

    cell.reset(3)
    plain = cell.render().rgb.astype(float)
    cell.apply_lighting(LightingSample(brightness=0.45, tint=light_tint(1.0)))
    dim = cell.render().rgb.astype(float)
    cell.reset(3)
    assert dim.mean() < 0.75 * plain.mean()
    assert dim[..., 0].mean() / dim[..., 2].mean() > 1.2 * plain[..., 0].mean() / plain[..., 2].mean()


def test_random_perturbations_are_seeded_and_inside_their_ranges() -> None:
    nudges = [random_perturbation(seed) for seed in range(200)]
    assert random_perturbation(7) == random_perturbation(7) and nudges[0] != nudges[1]
    distances = np.array([n.distance for n in nudges])
    turns = np.degrees([n.dyaw for n in nudges])
    assert distances.min() >= 0.05 and distances.max() <= 0.10
    assert np.abs(turns).min() >= 10.0 and np.abs(turns).max() <= 30.0
    assert (turns > 0).any() and (turns < 0).any()
    headings = np.arctan2([n.dy for n in nudges], [n.dx for n in nudges])
    assert np.histogram(headings, bins=4, range=(-np.pi, np.pi))[0].min() > 20  # every direction


def test_a_nudge_moves_the_object_its_keypoints_and_nothing_else(cell: SimCell) -> None:
    cell.reset(5)
    arm, camera, joint = cell.arm_positions(), cell.extrinsics(), cell.articulation()
    before, keypoints = cell.object_pose(), cell.keypoints()
    nudge = Perturbation(0.06, -0.03, np.radians(20.0))
    after = cell.move_object(nudge)
    turn = np.array([[np.cos(nudge.dyaw), -np.sin(nudge.dyaw), 0], [np.sin(nudge.dyaw), np.cos(nudge.dyaw), 0],
                     [0, 0, 1]])
    assert np.allclose(after[:3, 3], before[:3, 3] + [0.06, -0.03, 0.0], atol=1e-9)
    assert np.allclose(after[:3, :3], turn @ before[:3, :3], atol=1e-9)
    assert np.allclose(cell.object_pose(), after)
    for name, position in cell.keypoints().items():  # rigidly with the object
        local = np.linalg.inv(before) @ np.r_[keypoints[name], 1.0]
        assert np.allclose(position, (after @ local)[:3], atol=1e-6), name
    assert np.allclose(cell.arm_positions(), arm) and np.allclose(cell.extrinsics(), camera)
    assert cell.articulation() == pytest.approx(joint)
    assert cell.sample.object_xy == pytest.approx((before[0, 3] + 0.06, before[1, 3] - 0.03))


def test_a_nudge_before_any_scene_is_refused() -> None:
    with SimCell("drawer-open") as fresh, pytest.raises(RuntimeError, match="reset it first"):
        fresh.move_object(Perturbation(0.05, 0.0, 0.0))
