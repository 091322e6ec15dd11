"""A Meta-World v3 scene under the paper's protocol: random object pose (2-D translation and yaw), random camera
around the object with views where the arm hides the object rejected, RGBD + intrinsics + extrinsics, oracle
keypoints, scripted expert demos that work for rotated objects, and execution of end-effector trajectories by
tracking them with the mocap action space.

The Sawyer hand is driven through Meta-World's action space (mocap position deltas of at most 1 cm per step,
gripper effort). Stock `env.step` resets the mocap orientation to a fixed one every step; here it is set to the
orientation being tracked instead (the expert turns the hand with the object, so its demos are the stock demos
seen from the object's frame, and executed trajectories are tracked in full pose: position, orientation, gripper).
An episode has Meta-World's budget of 500 steps (approach + execution) and succeeds when the task's success
check (tasks.py, in the object frame) holds at any step, as in Meta-World's own evaluation.
"""

from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from kalm_envs.metaworld.camera import CameraModel, SceneRenderer, ViewSample, free_camera, sample_view
from kalm_envs.metaworld.tasks import MetaWorldTask, ObjectFrame, task_spec

YAW_RANGE = (-np.radians(25.0), np.radians(25.0))  # object yaw on the table (the paper gives no range: docs)
EPISODE_STEPS = 500  # Meta-World's max_path_length
MAX_VIEW_ATTEMPTS = 200
# The stock drawer stands flush against the table's back wall: turned, its back corners would sink into the
# wall (which then pushes the drawer open). Such objects are moved towards the robot until clear.
WALL_SHIFT = 0.01
MAX_WALL_SHIFTS = 20
MAX_OCCLUDED_FRACTION = 0.10  # reject a view when the arm hides more than this share of the object's pixels
VISIBLE_DEPTH_TOLERANCE = 0.015  # metres: a keypoint is seen when the rendered depth at its pixel agrees


@dataclass(frozen=True)
class ObjectPose:
    position: np.ndarray  # (3,) root body position in the world
    yaw: float  # radians about world z


@dataclass
class Scene:
    """The initial state of one episode as a calibrated RGBD camera and the oracle see it."""

    task: str
    seed: int
    object_pose: ObjectPose
    view: ViewSample
    view_attempts: int  # views drawn until one passed the occlusion check
    camera: CameraModel | None
    rgb: np.ndarray | None  # (H, W, 3) uint8
    depth: np.ndarray | None  # (H, W) float32 metres
    keypoints: np.ndarray  # (K, 3) world positions of the oracle keypoints
    keypoint_labels: tuple[str, ...]
    keypoint_pixels: np.ndarray  # (K, 2) int (u, v); -1 without a camera
    keypoint_visible: np.ndarray  # (K,) bool: inside the image and not hidden
    keypoint_features: np.ndarray  # (K, 3) RGB in [0, 1] at the keypoint pixel (zeros without a render)


@dataclass
class Demo:
    """One expert episode as an end-effector trajectory (hand body poses) with the gripper command."""

    ee_poses: np.ndarray  # (T, 4, 4) world poses of the hand
    gripper: np.ndarray  # (T,) command in [0 closed, 1 open]
    keypoints: np.ndarray  # (K, 3) oracle keypoints in the initial scene
    keypoint_features: np.ndarray  # (K, F)
    success: bool
    steps: int


@dataclass
class Outcome:
    success: bool
    steps: int  # env steps used (approach + execution)
    first_success_step: int  # -1 when never
    approach_error: float  # metres between the hand and the trajectory's first pose after the approach


def _yaw_quaternion(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])  # MuJoCo order (w, x, y, z)


def _scipy_rotation(wxyz: np.ndarray) -> Rotation:
    return Rotation.from_quat(np.asarray(wxyz, dtype=float), scalar_first=True)


def _quaternion_product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, a, b)
    return out


def _orthonormal(matrix: np.ndarray) -> np.ndarray:
    """The nearest rotation to a 3x3 matrix (predicted rotations are only approximately orthonormal)."""
    u, _, vt = np.linalg.svd(matrix)
    return u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt


def _nearest_depth_gap(depth: np.ndarray, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Smallest |rendered depth - point depth| in the 3x3 pixels around each point (points on edges round to
    a pixel of the background half the time)."""
    padded = np.pad(depth, 1, mode="edge")
    windows = np.stack([padded[v + dv, u + du] for dv in range(3) for du in range(3)], axis=1)
    return np.abs(windows - z[:, None]).min(axis=1)


def make_env(env_name: str):
    """A Meta-World v3 env with its task set, free of Meta-World's own random resets and step limit."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{env_name}-goal-observable"](seed=0)
    env.max_path_length = 10**9  # we count steps ourselves (EPISODE_STEPS)
    return env


class MetaWorldWorld:
    """One task's world. `reset(seed)` draws a scene; `run_expert()` / `execute(...)` play an episode in it."""

    def __init__(self, task: str, *, render: bool = True, width: int = 320, height: int = 240,
                 yaw_range: tuple[float, float] = YAW_RANGE):
        from metaworld.policies import ENV_POLICY_MAP

        self.spec: MetaWorldTask = task_spec(task)
        self.env = make_env(self.spec.env_name)
        self.model, self.data = self.env.model, self.env.data
        self.expert = ENV_POLICY_MAP[self.spec.env_name]()
        self.yaw_range = yaw_range
        self._object_body = self.model.body(self.spec.object_body).id
        self._base_quaternion = self.model.body_quat[self._object_body].copy()
        roots = self.model.body_rootid[self.model.geom_bodyid]
        self._object_geoms = np.flatnonzero(roots == self._object_body)
        self._robot_geoms = np.flatnonzero(roots == self.model.body_rootid[self.model.body("hand").id])
        object_joints = np.flatnonzero(self.model.body_rootid[self.model.jnt_bodyid] == self._object_body)
        self._object_qpos = self.model.jnt_qposadr[object_joints]
        self._object_qvel = self.model.jnt_dofadr[object_joints]
        self._allowed_contact_roots = {self._object_body, self.model.body("tablelink").id,
                                       int(self.model.body_rootid[self.model.body("hand").id])}
        self.renderer = SceneRenderer(self.model, width, height) if render else None
        self.pose = ObjectPose(np.zeros(3), 0.0)
        self._stock_mocap_quaternion = np.array([1.0, 0.0, 1.0, 0.0]) / np.sqrt(2.0)  # what env.step sets
        self._mocap_quaternion = self._stock_mocap_quaternion.copy()
        stock_set_xyz_action = self.env.set_xyz_action

        def set_xyz_action(action: np.ndarray) -> None:  # stock behaviour, then our orientation
            stock_set_xyz_action(action)
            self.data.mocap_quat[0] = self._mocap_quaternion

        self.env.set_xyz_action = set_xyz_action
        self._steps = 0
        self._first_success = -1
        self.env.reset()  # stock pose, yaw 0: where the articulation starts
        self._initial_object_qpos = self.data.qpos[self._object_qpos].copy()
        self._obs = self.env._get_obs()

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
        with contextlib.suppress(Exception):
            self.env.close()

    # --- scene -------------------------------------------------------------------------------------------
    def reset(self, seed: int) -> Scene:
        """Draw the object pose and the camera from `seed` (same seed, same scene) and reset the env."""
        rng = np.random.default_rng(seed)
        space = self.env._random_reset_space
        position, yaw = rng.uniform(space.low, space.high), float(rng.uniform(*self.yaw_range))
        for _ in range(MAX_WALL_SHIFTS):
            self._place_object(position, yaw)
            if not self._object_hits_scene():
                break
            position = position + np.array([0.0, -WALL_SHIFT, 0.0])
        else:
            raise RuntimeError(f"{self.spec.name} seed {seed}: the object stays in the table's wall after "
                               f"{MAX_WALL_SHIFTS} shifts of {WALL_SHIFT} m towards the robot")
        # the weld holds hand and mocap at a fixed relative orientation: hand = mocap * offset
        hand = Rotation.from_matrix(self.data.body("hand").xmat.reshape(3, 3))
        self._hand_from_mocap = _scipy_rotation(self.data.mocap_quat[0]).inv() * hand
        self._mocap_quaternion = _quaternion_product(_yaw_quaternion(self.pose.yaw), self._stock_mocap_quaternion)
        self._steps, self._first_success = 0, -1
        keypoints = self.keypoints()
        if self.renderer is None:  # no camera: the view is drawn (same random stream) but not checked
            return self._scene(seed, sample_view(rng, keypoints.mean(axis=0)), 1, None, keypoints)
        for attempt in range(1, MAX_VIEW_ATTEMPTS + 1):
            view = sample_view(rng, keypoints.mean(axis=0))
            if self._view_is_clear(view, keypoints):
                return self._scene(seed, view, attempt, free_camera(view, self.pose.yaw), keypoints)
        raise RuntimeError(f"{self.spec.name} seed {seed}: no view in {MAX_VIEW_ATTEMPTS} draws where the arm "
                           "leaves the object visible")

    def _place_object(self, position: np.ndarray, yaw: float) -> None:
        """Put the object's root body at `position` turned by `yaw` and reset the env around it."""
        self.pose = ObjectPose(position, yaw)
        self.model.body_quat[self._object_body] = _quaternion_product(_yaw_quaternion(self.pose.yaw),
                                                                      self._base_quaternion)
        self.env._last_rand_vec = position
        self.env._freeze_rand_vec = True
        self.model.body_pos[self._object_body] = position  # so the env's hand reset sweeps around the new pose
        self.env.reset()
        self._reset_object_joints()

    def _object_hits_scene(self) -> bool:
        """Whether the placed object touches the scene other than the table top (a rotated object near the
        table's edge can sink into its retaining wall, which then pushes drawers open)."""
        for contact in self.data.contact[: self.data.ncon]:
            roots = set(self.model.body_rootid[self.model.geom_bodyid[[contact.geom1, contact.geom2]]])
            if self._object_body in roots and not roots <= self._allowed_contact_roots:
                return True
        return False

    def _reset_object_joints(self) -> None:
        """Put the articulation where the env's yaw-0 reset leaves it. The env resets the hand with 50 physics
        steps while the object is already in place; a rotated object can be caught by that sweep (a drawer
        dragged open before the episode starts), so the object's joints are set again afterwards."""
        self.data.qpos[self._object_qpos] = self._initial_object_qpos
        self.data.qvel[self._object_qvel] = 0.0
        mujoco.mj_forward(self.model, self.data)
        self._obs = self.env._get_obs()

    def _scene(self, seed: int, view: ViewSample, attempts: int, camera: mujoco.MjvCamera | None,
               keypoints: np.ndarray) -> Scene:
        count = len(keypoints)
        labels = tuple(k.label for k in self.spec.keypoints)
        if camera is None:
            return Scene(self.spec.name, seed, self.pose, view, attempts, None, None, None, keypoints, labels,
                         np.full((count, 2), -1), np.ones(count, bool), np.zeros((count, 3), np.float32))
        model = self.renderer.camera_model(self.data, camera)
        rgb, depth = self.renderer.rgb(self.data, camera), self.renderer.depth(self.data, camera)
        uv, z = model.project(keypoints)
        pixels = np.round(uv).astype(int)
        inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < model.width) & (pixels[:, 1] >= 0) & \
                 (pixels[:, 1] < model.height) & (z > 0)
        u, v = np.clip(pixels[:, 0], 0, model.width - 1), np.clip(pixels[:, 1], 0, model.height - 1)
        visible = inside & (_nearest_depth_gap(depth, u, v, z) < VISIBLE_DEPTH_TOLERANCE)
        features = np.where(inside[:, None], rgb[v, u].astype(np.float32) / 255.0, 0.0).astype(np.float32)
        return Scene(self.spec.name, seed, self.pose, view, attempts, model, rgb, depth, keypoints, labels,
                     pixels, visible, features)

    def _view_is_clear(self, view: ViewSample, keypoints: np.ndarray) -> bool:
        """The view shows every keypoint inside the image and the arm hides at most a small share of the
        object: object pixels in a segmentation render, with the arm and with the arm's geoms hidden."""
        camera = free_camera(view, self.pose.yaw)
        model = self.renderer.camera_model(self.data, camera)
        uv, z = model.project(keypoints)
        if np.any(z <= 0) or np.any(uv < 0) or np.any(uv[:, 0] >= model.width) or np.any(uv[:, 1] >= model.height):
            return False
        with_arm = np.isin(self.renderer.geom_ids(self.data, camera), self._object_geoms).sum()
        groups = self.model.geom_group[self._robot_geoms].copy()
        self.model.geom_group[self._robot_geoms] = 5  # a group the renderer does not draw
        try:
            without_arm = np.isin(self.renderer.geom_ids(self.data, camera), self._object_geoms).sum()
        finally:
            self.model.geom_group[self._robot_geoms] = groups
        return without_arm > 0 and (1.0 - with_arm / without_arm) <= MAX_OCCLUDED_FRACTION

    # --- state -------------------------------------------------------------------------------------------
    def object_frame(self) -> ObjectFrame:
        return ObjectFrame(self.data, self.data.xpos[self._object_body], self.pose.yaw)

    def keypoints(self) -> np.ndarray:
        """Oracle keypoints (K, 3): fixed points of the task XML's bodies, in the world."""
        return np.array([self.data.body(k.body).xpos + self.data.body(k.body).xmat.reshape(3, 3) @ np.array(k.offset)
                         for k in self.spec.keypoints])

    def hand_pose(self) -> np.ndarray:
        pose = np.eye(4)
        pose[:3, :3] = self.data.body("hand").xmat.reshape(3, 3)
        pose[:3, 3] = self.data.body("hand").xpos
        return pose

    def success(self) -> bool:
        return self.spec.success(self.object_frame())

    @property
    def steps_left(self) -> int:
        return EPISODE_STEPS - self._steps

    def step(self, delta: np.ndarray, gripper_effort: float) -> None:
        """One env step: mocap moves by `delta` (actions, |component| <= 1 after scaling the vector down so its
        direction is kept), gripper effort in [-1 open, 1 closed]."""
        delta = np.asarray(delta, dtype=float)
        delta = delta / max(1.0, float(np.abs(delta).max()))
        self._obs, _, _, _, _ = self.env.step(np.append(delta, gripper_effort).astype(np.float32))
        self._steps += 1
        if self._first_success < 0 and self.success():
            self._first_success = self._steps

    # --- expert ------------------------------------------------------------------------------------------
    def _expert_action(self) -> np.ndarray:
        """The stock scripted expert, run on the observation seen from the object's frame: hand and object as
        they would be for an unrotated object at the same origin; its motion rotated back into the world."""
        frame = self.object_frame()
        virtual = self._obs.copy()
        virtual[:3] = frame.origin + frame.to_local(self._obs[:3])
        virtual[4:7] = frame.origin + self.spec.stock_object(frame)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # stock experts warn when their gains saturate the action
            action = np.asarray(self.expert.get_action(virtual), dtype=float)
        local = np.clip(action[:3], -1.0, 1.0)
        return np.append(frame.rotation @ local, np.clip(action[3], -1.0, 1.0))

    def run_expert(self, settle_steps: int = 5) -> Demo:
        """Play the expert from the current reset state until `settle_steps` after its first success (or the
        step budget), recording hand poses and gripper commands."""
        keypoints = self.keypoints()
        poses, efforts = [self.hand_pose()], []
        while self.steps_left > 0:
            action = self._expert_action()
            efforts.append(action[3])
            self.step(action[:3], action[3])
            poses.append(self.hand_pose())
            if self._first_success >= 0 and self._steps >= self._first_success + settle_steps:
                break
        efforts.append(efforts[-1])
        gripper = np.clip((1.0 - np.array(efforts)) / 2.0, 0.0, 1.0)
        return Demo(np.array(poses), gripper, keypoints, np.zeros((len(keypoints), 0), np.float32),
                    self._first_success >= 0, self._steps)

    # --- execution -----------------------------------------------------------------------------------------
    def execute(self, poses: np.ndarray, gripper: np.ndarray, *, gain: float = 25.0, tolerance: float = 0.01,
                approach_steps: int = 200, steps_per_waypoint: int = 8, settle_steps: int = 20) -> Outcome:
        """Track an end-effector trajectory (H, 4, 4) with gripper (H,): a straight approach from the current
        hand to the first pose (the free-space motion a planner would provide), then each waypoint in turn
        (until within `tolerance` or `steps_per_waypoint` steps), then hold the last one."""
        poses, gripper = np.asarray(poses, dtype=float), np.asarray(gripper, dtype=float)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or gripper.shape != (len(poses),):
            raise ValueError(f"execute: expected poses (H, 4, 4) and gripper (H,), got {poses.shape} and "
                             f"{gripper.shape}")
        if not (np.all(np.isfinite(poses)) and np.all(np.isfinite(gripper))):
            raise ValueError("execute: trajectory contains NaN or inf")
        efforts = 1.0 - 2.0 * np.clip(gripper, 0.0, 1.0)
        self._track(poses[0], efforts[0], gain, tolerance, approach_steps)
        approach_error = float(np.linalg.norm(self.data.body("hand").xpos - poses[0, :3, 3]))
        for target, effort in zip(poses, efforts, strict=True):
            self._track(target, effort, gain, tolerance, steps_per_waypoint)
        self._track(poses[-1], efforts[-1], gain, 0.0, settle_steps)
        return Outcome(self._first_success >= 0, self._steps, self._first_success, approach_error)

    def _track(self, target: np.ndarray, effort: float, gain: float, tolerance: float, max_steps: int) -> None:
        """Servo the hand towards a 4x4 target: orientation through the mocap, position by P control."""
        hand = Rotation.from_matrix(_orthonormal(target[:3, :3]))
        self._mocap_quaternion = (hand * self._hand_from_mocap.inv()).as_quat(scalar_first=True)
        for _ in range(min(max_steps, self.steps_left)):
            error = target[:3, 3] - self.data.body("hand").xpos
            if np.linalg.norm(error) < tolerance:
                return
            self.step(gain * error, effort)
