"""Cameras around the object (the paper's view distribution) and offscreen RGBD + segmentation renders.

View distribution (paper, Sec. IV-A): elevation in [0, pi/2] above the table plane, azimuth in [-pi/2, pi/2]
about the object's front (azimuth 0 looks at the object's front face, which faces the robot), distance in
[1.5, 2] m from the look-at point. MuJoCo's free camera (`MjvCamera`) renders the view; intrinsics follow from
the model's vertical field of view, extrinsics from `mjv_cameraInModel` (the mono camera the renderer used).
Camera convention of the returned extrinsics: OpenCV optical frame (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from kalm_msgs_py.camera import intrinsics_from_fovy

ELEVATION_RANGE = (0.0, np.pi / 2)
AZIMUTH_RANGE = (-np.pi / 2, np.pi / 2)
DISTANCE_RANGE = (1.5, 2.0)


@dataclass(frozen=True)
class ViewSample:
    """A view around the object: angles in radians (paper convention), distance in metres."""

    elevation: float
    azimuth: float
    distance: float
    lookat: tuple[float, float, float]


@dataclass(frozen=True)
class CameraModel:
    intrinsics: np.ndarray  # (3, 3) pinhole K
    world_from_camera: np.ndarray  # (4, 4) OpenCV optical frame in the world
    width: int
    height: int

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> pixel coordinates (N, 2) as (u, v) and depths along the optical axis (N,)."""
        camera_from_world = np.linalg.inv(self.world_from_camera)
        in_camera = (camera_from_world[:3, :3] @ np.asarray(points, dtype=float).T).T + camera_from_world[:3, 3]
        depth = in_camera[:, 2]
        uv = (self.intrinsics @ in_camera.T).T
        return uv[:, :2] / uv[:, 2:3], depth

    def backproject(self, u: np.ndarray, v: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixels with their depth along the optical axis -> world points (N, 3)."""
        k = self.intrinsics
        rays = np.stack([(np.asarray(u) - k[0, 2]) / k[0, 0], (np.asarray(v) - k[1, 2]) / k[1, 1],
                         np.ones_like(np.asarray(u, dtype=float))], axis=-1)
        in_camera = rays * np.asarray(depth, dtype=float)[..., None]
        return in_camera @ self.world_from_camera[:3, :3].T + self.world_from_camera[:3, 3]


def sample_view(rng: np.random.Generator, lookat: np.ndarray) -> ViewSample:
    return ViewSample(elevation=float(rng.uniform(*ELEVATION_RANGE)), azimuth=float(rng.uniform(*AZIMUTH_RANGE)),
                      distance=float(rng.uniform(*DISTANCE_RANGE)), lookat=tuple(float(x) for x in lookat))


def free_camera(view: ViewSample, object_yaw: float) -> mujoco.MjvCamera:
    """The MuJoCo free camera for a view. MuJoCo places the camera at lookat - distance * forward with
    forward = (cos el cos az, cos el sin az, sin el) in degrees, elevation negative when looking down; the
    object's front faces its local -y, so the paper's azimuth 0 is MuJoCo azimuth 90 deg + the object's yaw."""
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.lookat[:] = view.lookat
    camera.distance = view.distance
    camera.azimuth = float(np.degrees(np.pi / 2 + object_yaw + view.azimuth))
    camera.elevation = float(-np.degrees(view.elevation))
    return camera


class SceneRenderer:
    """One offscreen renderer per model (with osmesa a second live renderer returns garbage: PLATFORM.md)."""

    def __init__(self, model: mujoco.MjModel, width: int, height: int):
        model.vis.quality.offsamples = 0  # no multisampling: ~10x faster on llvmpipe
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        self.model = model
        self.width, self.height = width, height
        self._renderer = mujoco.Renderer(model, height=height, width=width)
        self._options = mujoco.MjvOption()
        self._options.sitegroup[:] = 0  # hide sites (the env's goal marker would be a free hint)

    def close(self) -> None:
        self._renderer.close()

    def _update(self, data: mujoco.MjData, camera: mujoco.MjvCamera) -> None:
        self._renderer.update_scene(data, camera, self._options)
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def camera_model(self, data: mujoco.MjData, camera: mujoco.MjvCamera) -> CameraModel:
        self._update(data, camera)
        position, forward, up = np.zeros(3), np.zeros(3), np.zeros(3)
        mujoco.mjv_cameraInModel(position, forward, up, self._renderer.scene)
        right = np.cross(forward, up)
        world_from_camera = np.eye(4)
        world_from_camera[:3, :3] = np.stack([right, -up, forward], axis=1)
        world_from_camera[:3, 3] = position
        # The sim cell's intrinsics (principal point at (W - 1) / 2, (H - 1) / 2: pixel centres on integer
        # indices). W / 2 here put every back-projected point half a pixel off, 3-4 mm at 2 m, and cost the
        # distilled lever 26 points of policy success (docs/benchmarks.md).
        intrinsics = intrinsics_from_fovy(self.model.vis.global_.fovy, self.width, self.height).matrix
        return CameraModel(intrinsics, world_from_camera, self.width, self.height)

    def rgb(self, data: mujoco.MjData, camera: mujoco.MjvCamera) -> np.ndarray:
        self._update(data, camera)
        return self._renderer.render().copy()

    def depth(self, data: mujoco.MjData, camera: mujoco.MjvCamera) -> np.ndarray:
        """Depth in metres along the optical axis, float32."""
        self._renderer.enable_depth_rendering()
        try:
            self._update(data, camera)
            return self._renderer.render().astype(np.float32)
        finally:
            self._renderer.disable_depth_rendering()

    def geom_ids(self, data: mujoco.MjData, camera: mujoco.MjvCamera) -> np.ndarray:
        """Per-pixel geom id (-1 where no geom is seen)."""
        self._renderer.enable_segmentation_rendering()
        try:
            self._update(data, camera)
            segmentation = self._renderer.render()
        finally:
            self._renderer.disable_segmentation_rendering()
        ids, types = segmentation[..., 0], segmentation[..., 1]
        return np.where(types == mujoco.mjtObj.mjOBJ_GEOM, ids, -1)
