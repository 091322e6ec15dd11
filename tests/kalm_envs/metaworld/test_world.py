"""Meta-World worlds under the paper's protocol: success in the object frame, experts under rotation, cameras,
occlusion rejection, oracle keypoints, and execution of recorded trajectories."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from kalm_envs.metaworld.camera import AZIMUTH_RANGE, DISTANCE_RANGE, ELEVATION_RANGE
from kalm_envs.metaworld.tasks import TASKS, task_spec
from kalm_envs.metaworld.world import MAX_OCCLUDED_FRACTION, MetaWorldWorld
from kalm_policy.dataset import DemoRecord, decode_poses, execution_segment, resample, transform_poses

TASK_NAMES = list(TASKS)


@pytest.fixture(scope="module", params=TASK_NAMES)
def world(request):
    world = MetaWorldWorld(request.param, render=True, width=160, height=120)
    yield world
    world.close()


@pytest.mark.parametrize("task", TASK_NAMES)
def test_object_frame_success_equals_the_stock_flag_when_not_rotated(task):
    """At yaw 0 our success (targets in the object frame) must be the env's own flag at every step."""
    world = MetaWorldWorld(task, render=False, yaw_range=(0.0, 0.0))
    for seed in range(2):
        world.reset(seed)
        agree, flags = 0, []
        while world.steps_left > 0 and world.steps_left > 500 - 150:
            action = world._expert_action()
            world.step(action[:3], action[3])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                _, info = world.env.evaluate_state(world.env._get_obs(), np.append(action[:3], action[3]))
            flags.append(bool(info["success"]))
            agree += bool(info["success"]) == world.success()
        assert any(flags), f"{task}: the expert never succeeded, the comparison says nothing"
        assert agree == len(flags)
    world.close()


@pytest.mark.parametrize("task", TASK_NAMES)
def test_expert_success_is_unchanged_by_rotation(task):
    results = {}
    for label, yaw_range in (("axis-aligned", (0.0, 0.0)), ("rotated", None)):
        world = MetaWorldWorld(task, render=False) if yaw_range is None else \
            MetaWorldWorld(task, render=False, yaw_range=yaw_range)
        yaws, successes = [], []
        for seed in range(6):
            world.reset(100 + seed)
            yaws.append(world.pose.yaw)
            successes.append(world.run_expert().success)
        world.close()
        results[label] = (np.degrees(np.abs(yaws)).max(), sum(successes))
    assert results["rotated"][0] > 10.0  # the objects really were turned
    assert results["axis-aligned"][1] == results["rotated"][1] == 6, results


def test_scene_camera_follows_the_paper_distribution_and_sees_the_object(world):
    for seed in range(3):
        scene = world.reset(seed)
        view = scene.view
        assert ELEVATION_RANGE[0] <= view.elevation <= ELEVATION_RANGE[1]
        assert AZIMUTH_RANGE[0] <= view.azimuth <= AZIMUTH_RANGE[1]
        assert DISTANCE_RANGE[0] <= view.distance <= DISTANCE_RANGE[1]
        camera = scene.camera
        position = camera.world_from_camera[:3, 3]
        np.testing.assert_allclose(np.linalg.norm(position - np.array(view.lookat)), view.distance, atol=1e-6)
        rotation = camera.world_from_camera[:3, :3]
        np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-6)
        assert scene.rgb.shape == (120, 160, 3) and scene.depth.shape == (120, 160)
        assert scene.keypoints.shape == (len(world.spec.keypoints), 3)
        assert np.all((scene.keypoint_pixels >= 0) & (scene.keypoint_pixels < [160, 120]))
        # the arm hides at most MAX_OCCLUDED_FRACTION of the object (recomputed here independently)
        assert occluded_fraction(world, scene) <= MAX_OCCLUDED_FRACTION


def occluded_fraction(world: MetaWorldWorld, scene) -> float:
    from kalm_envs.metaworld.camera import free_camera

    camera = free_camera(scene.view, scene.object_pose.yaw)
    seen = np.isin(world.renderer.geom_ids(world.data, camera), world._object_geoms).sum()
    groups = world.model.geom_group.copy()
    world.model.geom_group[world._robot_geoms] = 5
    alone = np.isin(world.renderer.geom_ids(world.data, camera), world._object_geoms).sum()
    world.model.geom_group[:] = groups
    return 1.0 - seen / alone


def test_depth_intrinsics_and_extrinsics_agree_with_the_keypoints(world):
    scene = world.reset(7)
    visible = scene.keypoint_visible
    assert visible.any()
    _, z = scene.camera.project(scene.keypoints[visible])
    for (u0, v0), depth, keypoint in zip(scene.keypoint_pixels[visible], z, scene.keypoints[visible], strict=True):
        # the pixel of the 3x3 neighbourhood that saw the keypoint (thin parts are ~1 px wide at this size)
        window = [(u, v) for u in range(u0 - 1, u0 + 2) for v in range(v0 - 1, v0 + 2)
                  if 0 <= u < scene.camera.width and 0 <= v < scene.camera.height]
        u, v = min(window, key=lambda p: abs(scene.depth[p[1], p[0]] - depth))
        point = scene.camera.backproject(np.array([u]), np.array([v]), scene.depth[v, u][None])[0]
        footprint = depth / scene.camera.intrinsics[0, 0]  # metres per pixel
        assert np.linalg.norm(point - keypoint) < 0.015 + 2 * footprint


@pytest.mark.parametrize("world", ["lever-pull"], indirect=True)  # one renderer alive at a time (osmesa)
def test_each_pixel_sees_along_the_ray_through_its_centre(world):
    """The rendered depth at pixel (u, v) is where MuJoCo's ray through that pixel's centre, as the camera model
    back-projects it, hits the scene: a principal point half a pixel off (W / 2 instead of (W - 1) / 2) is
    1.7 mm off at the median here and put the lever's demo keypoints 0.4-0.9 cm off."""
    import mujoco

    scene = world.reset(3)
    rng = np.random.default_rng(0)
    u, v = rng.integers(0, scene.camera.width, 600), rng.integers(0, scene.camera.height, 600)
    depth = scene.depth[v, u]
    keep = np.isfinite(depth) & (depth > 0) & (depth < 5)
    origin = scene.camera.world_from_camera[:3, 3]
    forward = scene.camera.world_from_camera[:3, 2]
    ends = scene.camera.backproject(u[keep], v[keep], np.ones(int(keep.sum())))
    differences, geom = [], np.zeros(1, np.int32)
    for end, seen in zip(ends, depth[keep], strict=True):
        ray = (end - origin) / np.linalg.norm(end - origin)
        distance = mujoco.mj_ray(world.model, world.data, origin, ray, None, 1, -1, geom)
        if distance >= 0:
            differences.append(distance * (ray @ forward) - seen)
    assert len(differences) > 100
    median = float(np.median(np.abs(differences)))
    assert median < 5e-4, f"rendered depth and ray depth differ by {1000 * median:.2f} mm at the median"


@pytest.mark.parametrize("world", ["drawer-open"], indirect=True)  # one renderer alive at a time (osmesa)
def test_views_where_the_arm_hides_the_object_are_rejected(world):
    from kalm_envs.metaworld.camera import ViewSample

    world.reset(0)
    keypoints = world.keypoints()
    behind_arm = ViewSample(elevation=0.3, azimuth=0.0, distance=1.8, lookat=tuple(keypoints.mean(0)))
    above = ViewSample(elevation=1.4, azimuth=0.0, distance=1.8, lookat=tuple(keypoints.mean(0)))
    # from the robot's side, low, the arm stands between camera and drawer; from above it does not
    assert not world._view_is_clear(behind_arm, keypoints)
    assert world._view_is_clear(above, keypoints)


def test_oracle_keypoints_move_and_turn_with_the_object():
    world = MetaWorldWorld("button-side", render=False)
    reference = None
    for seed in range(3):
        world.reset(seed)
        local = np.array([world.object_frame().to_local(p) for p in world.keypoints()])
        reference = local if reference is None else reference
        np.testing.assert_allclose(local, reference, atol=1e-9)
    np.testing.assert_allclose(world.keypoints()[0], world.data.site("buttonStart").xpos, atol=1e-9)
    world.close()


def test_executing_the_experts_resampled_trajectory_succeeds():
    world = MetaWorldWorld("drawer-open", render=False)
    world.reset(11)
    demo = world.run_expert()
    assert demo.success
    record = DemoRecord(demo.ee_poses, demo.gripper, demo.keypoints)
    poses, gripper = resample(*execution_segment(record, 0.15))
    world.reset(11)
    outcome = world.execute(poses, gripper)
    assert outcome.success and outcome.approach_error < 0.02
    # a trajectory 20 cm off to the side misses the handle
    world.reset(11)
    shifted = transform_poses(np.array([[1, 0, 0, 0.2], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), poses)
    assert not world.execute(shifted, gripper).success
    world.close()


def test_unknown_task_and_bad_trajectory_are_clear_errors():
    with pytest.raises(ValueError, match="unknown Meta-World task 'drawer-opne'"):
        task_spec("drawer-opne")
    world = MetaWorldWorld("button-top", render=False)
    world.reset(0)
    poses, gripper = decode_poses(np.zeros((1, 48, 10)) + [0, 0, 0, 1, 0, 0, 0, 1, 0, 1])
    poses[0, 5, 0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        world.execute(poses[0], gripper[0])
    world.close()
