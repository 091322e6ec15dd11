"""The simulated cell: one task scene, reset by seed, stepped, commanded with joint trajectories, rendered.

`SimCell` is the core that both the ROS bridge node and `kalm record` drive. It owns the MuJoCo model and data,
applies a `SceneSample` (see randomization.py) on reset, executes a checked joint trajectory (piecewise-linear
position reference with velocity feed-forward into the arm's PD actuators), and renders the scene and wrist
cameras as RGBD frames with their intrinsics and extrinsics.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from kalm_cell.sim.camera import (
    PinholeIntrinsics,
    RgbdFrame,
    RgbdRenderer,
    camera_extrinsics,
    camera_intrinsics,
    look_at,
    optical_to_mujoco_quat,
)
from kalm_cell.sim.franka import (
    ARM_KP,
    ARM_KV,
    HOME_POSE,
    NAMES,
    arm_dof_addresses,
    arm_qpos_addresses,
    finger_qpos_addresses,
)
from kalm_cell.sim.limits import CheckedTrajectory, TrajectoryChecker
from kalm_cell.sim.randomization import (
    LightingSample,
    Perturbation,
    RandomizationConfig,
    SceneSample,
    add_depth_noise,
    camera_position,
    draw_scene,
    object_front,
)
from kalm_cell.sim.scene import (
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    LIGHTS,
    OBJECT_BODY,
    SCENE_CAMERA,
    build_model,
    yaw_quaternion,
)
from kalm_cell.sim.tasks import DEFAULT_TASK, TaskSpec, task_spec
from kalm_planner.description import FINGER_MAX_OPENING, FrankaDescription

CAMERAS = {"scene": SCENE_CAMERA, "wrist": NAMES.wrist_camera}
SETTLE_AFTER_RESET = 0.3  # s of physics after a reset so contacts and springs come to rest


@dataclass(frozen=True)
class CellConfig:
    description: FrankaDescription = field(default_factory=FrankaDescription)
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)
    width: int = IMAGE_WIDTH
    height: int = IMAGE_HEIGHT


@dataclass(frozen=True)
class TaskStatus:
    success: bool  # the success check has held at some time since the reset (Meta-World's episode success)
    holds_now: bool  # the success check holds in the current state
    progress: float  # [0, 1]
    quantity: float  # drawer opening (m), button depth (m) or lever angle (rad)
    nearest: float = float("nan")  # the quantity nearest success since the reset
    approach: float = float("nan")  # m: the tool's closest approach to the task's keypoint site since the reset
    summary: str = ""  # the success condition against the quantity (TaskSpec.describe) and the tool's approach


@dataclass(frozen=True)
class ExecutionStatus:
    active: bool
    point_index: int  # waypoint most recently passed
    progress: float  # [0, 1] of the trajectory's duration
    time_from_start: float


class _Execution:
    """Reference signals of one checked trajectory, sampled by simulation time."""

    def __init__(self, trajectory: CheckedTrajectory, start_time: float, start_q: np.ndarray,
                 start_gripper: float):
        times = trajectory.times
        self.trajectory = trajectory
        self.start_time = start_time
        # Prepend the current state at t = 0 unless the trajectory starts there.
        if times[0] > 0:
            self.times = np.concatenate([[0.0], times])
            self.positions = np.vstack([start_q, trajectory.positions])
            gripper = trajectory.gripper
            self.gripper = None if gripper is None else np.concatenate([[start_gripper], gripper])
            self.offset = 1
        else:
            self.times, self.positions, self.gripper, self.offset = times, trajectory.positions, trajectory.gripper, 0
        self.duration = float(self.times[-1])

    def reference(self, now: float) -> tuple[np.ndarray, np.ndarray, float | None]:
        """(position, velocity, gripper opening or None) at simulation time `now`."""
        t = now - self.start_time
        if t >= self.duration or len(self.times) == 1:
            gripper = None if self.gripper is None else float(self.gripper[-1])
            return self.positions[-1], np.zeros(7), gripper
        segment = int(np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2))
        span = self.times[segment + 1] - self.times[segment]
        alpha = (t - self.times[segment]) / span
        delta = self.positions[segment + 1] - self.positions[segment]
        position = self.positions[segment] + alpha * delta
        gripper = None
        if self.gripper is not None:
            gripper = float(self.gripper[segment] + alpha * (self.gripper[segment + 1] - self.gripper[segment]))
        return position, delta / span, gripper

    def point_index(self, now: float) -> int:
        t = now - self.start_time
        passed = int(np.searchsorted(self.times, t, side="right")) - 1 - self.offset
        return int(np.clip(passed, 0, len(self.trajectory.times) - 1))


class SimCell:
    """One simulated Franka cell. Not thread-safe: drive it from one thread."""

    def __init__(self, task: str = DEFAULT_TASK, config: CellConfig | None = None):
        self.config = config or CellConfig()
        self.task: TaskSpec = task_spec(task)
        self.sample: SceneSample | None = None
        self._renderer: RgbdRenderer | None = None
        self._execution: _Execution | None = None
        self._checker: TrajectoryChecker | None = None
        self._frame_index = 0
        self._achieved = False
        self._nearest = float("nan")  # since the reset: the quantity nearest success
        self._approach = float("inf")  # since the reset: the tool's closest approach to the keypoint site (m)
        self._tracking = False  # whether step() keeps the two above (not while a reset settles the scene)
        self._load_model()

    # -- model and reset -------------------------------------------------------------------------------------
    def _load_model(self) -> None:
        self.close_renderer()
        self.model = build_model(self.task.object, self.config.description)
        self.data = mujoco.MjData(self.model)
        self._arm_qpos = arm_qpos_addresses(self.model)
        self._arm_dof = arm_dof_addresses(self.model)
        self._finger_qpos = finger_qpos_addresses(self.model)
        self._arm_actuators = np.array([self.model.actuator(n).id for n in NAMES.arm_actuators])
        self._gripper_actuator = self.model.actuator(NAMES.gripper_actuator).id
        self._tool_site = self.model.site(NAMES.tool_site).id
        self._object_body = self.model.body(OBJECT_BODY).id
        self._object_joint_qpos = self.model.jnt_qposadr[self.model.joint(self.task.object.joint).id]
        self._camera_ids = {key: self.model.camera(name).id for key, name in CAMERAS.items()}
        self._robot_bodies = {i for i in range(self.model.nbody) if self.model.body(i).name.startswith("panda_")}
        self._feedforward = ARM_KV / ARM_KP

    def reset(self, seed: int, task: str | None = None) -> SceneSample:
        """Put the cell in the scene of (task, seed): same arguments, same scene."""
        if task is not None and task != self.task.name:
            new_task = task_spec(task)
            rebuild = new_task.object != self.task.object
            self.task = new_task
            if rebuild:
                self._load_model()
        self._execution = None
        self._frame_index = 0
        self._achieved = False
        self._tracking = False
        mujoco.mj_resetData(self.model, self.data)
        sample = draw_scene(self.task, seed, self.config.randomization, self._place_and_check_view)
        self._apply(sample)
        self.step_for(SETTLE_AFTER_RESET)
        self.data.time = 0.0
        self._achieved = False
        self._keypoint_site = self.model.site(self.task.keypoint_site).id
        self._nearest, self._approach = self.task.progress_quantity(self.articulation()), float("inf")
        self._tracking = True
        self._track()
        self.sample = sample
        return sample

    def move_object(self, nudge: Perturbation) -> np.ndarray:
        """Nudge the object on the table during a trial (the arm, the object's joint and the camera keep their
        state; `sample` records where the object is now); the object's new pose. Before a reset: RuntimeError."""
        if self.sample is None:
            raise RuntimeError("the cell has no scene yet: reset it first")
        x, y = self.sample.object_xy
        self.sample = replace(self.sample, object_xy=(x + nudge.dx, y + nudge.dy),
                              object_yaw=self.sample.object_yaw + nudge.dyaw)
        self.model.body_pos[self._object_body] = [x + nudge.dx, y + nudge.dy, 0.0]
        self.model.body_quat[self._object_body] = yaw_quaternion(self.sample.object_yaw)
        mujoco.mj_forward(self.model, self.data)
        return self.object_pose()

    def _place_and_check_view(self, sample: SceneSample) -> bool:
        self._apply(sample)
        return self._keypoint_visible()

    def _apply(self, sample: SceneSample) -> None:
        model, data = self.model, self.data
        model.body_pos[self._object_body] = [sample.object_xy[0], sample.object_xy[1], 0.0]
        model.body_quat[self._object_body] = yaw_quaternion(sample.object_yaw)
        data.qpos[:] = model.qpos0
        data.qvel[:] = 0.0
        data.qpos[self._arm_qpos] = HOME_POSE
        data.qpos[self._finger_qpos] = FINGER_MAX_OPENING
        data.qpos[self._object_joint_qpos] = self.task.initial_joint
        data.ctrl[self._arm_actuators] = HOME_POSE
        data.ctrl[self._gripper_actuator] = FINGER_MAX_OPENING
        self._apply_camera(sample)
        self._apply_lighting(sample)
        mujoco.mj_forward(model, data)

    def _apply_camera(self, sample: SceneSample) -> None:
        position, target = camera_position(sample.object_xy, sample.object_yaw, self.task.camera_target_height,
                                           sample.camera_elevation, sample.camera_azimuth, sample.camera_distance)
        pose = look_at(position, target, fallback_up=object_front(sample.object_yaw))
        camera = self._camera_ids["scene"]
        self.model.cam_pos[camera] = pose[:3, 3]
        self.model.cam_quat[camera] = optical_to_mujoco_quat(pose)

    def _apply_lighting(self, sample: SceneSample) -> None:
        self.apply_lighting(sample.lighting)

    def apply_lighting(self, light: LightingSample) -> None:
        """Light the scene with `light` until the next reset (a benchmark's fixed dim or tinted light)."""
        key, fill = (self.model.light(name).id for name in LIGHTS)
        direction = np.asarray(light.key_direction, dtype=float)
        self.model.light_dir[key] = direction / np.linalg.norm(direction)
        self.model.light_diffuse[key] = light.rgb(light.key_diffuse)
        self.model.light_diffuse[fill] = light.rgb(light.fill_diffuse)
        self.model.vis.headlight.ambient[:] = light.rgb(light.ambient)
        self.model.vis.headlight.diffuse[:] = light.rgb(light.headlight_diffuse)

    def _keypoint_visible(self) -> bool:
        """Does a ray from the scene camera reach the task's keypoint without touching the robot?"""
        camera = self._camera_ids["scene"]
        origin = self.data.cam_xpos[camera].copy()
        target = self.data.site_xpos[self.model.site(self.task.keypoint_site).id]
        direction = target - origin
        distance = float(np.linalg.norm(direction))
        geom = np.array([-1], dtype=np.int32)
        visible_groups = np.array([0, 1, 0, 0, 0, 0], dtype=np.uint8)
        hit = mujoco.mj_ray(self.model, self.data, origin, direction / distance, visible_groups, 1, -1, geom)
        if hit < 0 or geom[0] < 0:
            return True
        return int(self.model.geom_bodyid[geom[0]]) not in self._robot_bodies

    # -- stepping and commands ---------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    def step(self, steps: int = 1) -> None:
        for _ in range(steps):
            if self._execution is not None:
                position, velocity, gripper = self._execution.reference(self.time)
                self._command(position, velocity, gripper)
            mujoco.mj_step(self.model, self.data)
            if not self._achieved and self.task.success(float(self.data.qpos[self._object_joint_qpos])):
                self._achieved = True
        if self._tracking:
            self._track()

    def _track(self) -> None:
        """Keep the quantity nearest success and the tool's closest approach to the keypoint site (per step call:
        the bridge's control tick)."""
        quantity = self.task.progress_quantity(self.articulation())
        if self.task.shortfall(quantity) < self.task.shortfall(self._nearest):
            self._nearest = quantity
        offset = self.data.site_xpos[self._tool_site] - self.data.site_xpos[self._keypoint_site]
        self._approach = min(self._approach, float(np.sqrt(offset @ offset)))

    def step_for(self, seconds: float) -> None:
        self.step(max(0, int(round(seconds / self.timestep))))

    def _command(self, position: np.ndarray, velocity: np.ndarray, gripper: float | None) -> None:
        ctrl_range = self.model.actuator_ctrlrange[self._arm_actuators]
        self.data.ctrl[self._arm_actuators] = np.clip(position + self._feedforward * velocity,
                                                      ctrl_range[:, 0], ctrl_range[:, 1])
        if gripper is not None:
            self.data.ctrl[self._gripper_actuator] = gripper * FINGER_MAX_OPENING

    def check(self, names: list[str] | tuple[str, ...], positions: np.ndarray, times: np.ndarray,
              gripper: np.ndarray | list[float] = ()) -> CheckedTrajectory:
        """The shared safety checks against the current state; names are the graph's arm joint names.

        Raises TrajectoryRejected (naming each violated limit and waypoint) and then nothing moves.
        """
        if self._checker is None:
            self._checker = TrajectoryChecker(self.config.description)
        return self._checker.check(names, positions, times, gripper, self.arm_positions())

    def start_trajectory(self, trajectory: CheckedTrajectory) -> None:
        """Begin executing a checked trajectory now (replacing any running one)."""
        self._execution = _Execution(trajectory, self.time, self.arm_positions(), self.gripper_opening())

    def stop_trajectory(self) -> None:
        """Hold the current position."""
        self._execution = None
        self._command(self.arm_positions(), np.zeros(7), None)

    def execution_status(self) -> ExecutionStatus:
        execution = self._execution
        if execution is None:
            return ExecutionStatus(active=False, point_index=0, progress=1.0, time_from_start=0.0)
        elapsed = self.time - execution.start_time
        progress = 1.0 if execution.duration <= 0 else min(1.0, elapsed / execution.duration)
        return ExecutionStatus(active=elapsed < execution.duration, point_index=execution.point_index(self.time),
                               progress=progress, time_from_start=elapsed)

    def run_trajectory(self, trajectory: CheckedTrajectory, settle: float = 0.3,
                       on_step: Callable[[SimCell], None] | None = None) -> None:
        """Execute a checked trajectory to its end plus `settle` seconds, calling `on_step` after every step."""
        self.start_trajectory(trajectory)
        end = self.time + self._execution.duration + settle
        while self.time < end - 1e-9:
            self.step()
            if on_step is not None:
                on_step(self)

    # -- state -------------------------------------------------------------------------------------------------
    def arm_positions(self) -> np.ndarray:
        return self.data.qpos[self._arm_qpos].copy()

    def arm_velocities(self) -> np.ndarray:
        return self.data.qvel[self._arm_dof].copy()

    def arm_efforts(self) -> np.ndarray:
        return self.data.actuator_force[self._arm_actuators].copy()

    def finger_positions(self) -> np.ndarray:
        return self.data.qpos[self._finger_qpos].copy()

    def gripper_opening(self) -> float:
        """Opening in [0 closed, 1 open] (mean of the two fingers)."""
        return float(np.clip(self.finger_positions().mean() / FINGER_MAX_OPENING, 0.0, 1.0))

    def tool_pose(self) -> np.ndarray:
        pose = np.eye(4)
        pose[:3, :3] = self.data.site_xmat[self._tool_site].reshape(3, 3)
        pose[:3, 3] = self.data.site_xpos[self._tool_site]
        return pose

    def object_pose(self) -> np.ndarray:
        """Pose of the object frame O (on the table, Meta-World axes) in the world."""
        pose = np.eye(4)
        pose[:3, :3] = self.data.xmat[self._object_body].reshape(3, 3)
        pose[:3, 3] = self.data.xpos[self._object_body]
        return pose

    def site_position(self, site: str) -> np.ndarray:
        return self.data.site_xpos[self.model.site(site).id].copy()

    def site_pose(self, site: str) -> np.ndarray:
        index = self.model.site(site).id
        pose = np.eye(4)
        pose[:3, :3] = self.data.site_xmat[index].reshape(3, 3)
        pose[:3, 3] = self.data.site_xpos[index]
        return pose

    def keypoints(self) -> dict[str, np.ndarray]:
        """Oracle keypoints (world positions of the object's named sites), for evaluation only."""
        return {site: self.site_position(site) for site, _body, _pos in self.task.object.sites}

    def articulation(self) -> float:
        return float(self.data.qpos[self._object_joint_qpos])

    def task_status(self) -> TaskStatus:
        joint = self.articulation()
        holds = self.task.success(joint)
        quantity = self.task.progress_quantity(joint)
        summary = self.task.describe(quantity, self._nearest)
        if self._achieved and not holds:
            summary += f"; success held earlier (at {self.task.format(self._nearest)})"
        if np.isfinite(self._approach):
            summary += f"; the tool came within {self._approach:.3f} m of the {self.task.keypoint_site}"
        return TaskStatus(success=self._achieved or holds, holds_now=holds, progress=self.task.progress(joint),
                          quantity=quantity, nearest=self._nearest, approach=self._approach, summary=summary)

    # -- cameras -----------------------------------------------------------------------------------------------
    def intrinsics(self, camera: str = "scene") -> PinholeIntrinsics:
        return camera_intrinsics(self.model, self._camera_id(camera), self.config.width, self.config.height)

    def extrinsics(self, camera: str = "scene") -> np.ndarray:
        return camera_extrinsics(self.model, self.data, self._camera_id(camera))

    def _camera_id(self, camera: str) -> int:
        if camera not in self._camera_ids:
            raise ValueError(f"unknown camera '{camera}' (cameras: {', '.join(self._camera_ids)})")
        return self._camera_ids[camera]

    def render(self, camera: str = "scene") -> RgbdFrame:
        """RGBD frame of `camera` at the current state (with the scene's depth noise, if any)."""
        camera_id = self._camera_id(camera)
        if self._renderer is None:
            self._renderer = RgbdRenderer(self.model, self.config.width, self.config.height)
        rgb, depth = self._renderer.render(self.data, camera_id)
        if self.sample is not None:
            depth = add_depth_noise(depth, self.sample, self._frame_index)
        self._frame_index += 1
        return RgbdFrame(rgb=rgb, depth=depth, intrinsics=self.intrinsics(camera),
                         extrinsics=camera_extrinsics(self.model, self.data, camera_id), stamp=self.time)

    def close_renderer(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def close(self) -> None:
        self.close_renderer()

    def __enter__(self) -> SimCell:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
