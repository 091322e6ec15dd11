"""Cameras of the sim cell: pinhole intrinsics, extrinsics in the ROS optical convention, one-pass RGBD rendering.

Conventions. Intrinsics follow sensor_msgs/CameraInfo (pixel centres at integer coordinates, so the principal
point of a symmetric MuJoCo frustum is ((W-1)/2, (H-1)/2)). Extrinsics are the camera's optical frame in the
world (robot base) frame: x right, y down, z forward; MuJoCo cameras look along their -z with +y up, so
R_optical = R_mujoco @ diag(1, -1, -1). Depth is metric z-depth along the optical axis (float32 metres).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from kalm_msgs_py.camera import Intrinsics as PinholeIntrinsics  # one pinhole type for sim, graph and cores
from kalm_msgs_py.camera import intrinsics_from_fovy

MUJOCO_TO_OPTICAL = np.diag([1.0, -1.0, -1.0])
MAX_DEPTH = 10.0  # m, RealSense D435 range; farther surfaces read as no depth


@dataclass(frozen=True)
class RgbdFrame:
    """One rendered view: colour (H, W, 3) uint8 RGB, depth (H, W) float32 metres (NaN = no return)."""

    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: PinholeIntrinsics
    extrinsics: np.ndarray  # 4x4 camera optical frame -> world
    stamp: float  # simulation time, seconds


def look_at(position: np.ndarray, target: np.ndarray, fallback_up: np.ndarray) -> np.ndarray:
    """4x4 optical-frame pose at `position` looking at `target`, image "up" towards world +z.

    When the view is (nearly) vertical, `fallback_up` (a horizontal direction) gives the image's up instead.
    """
    position, target = np.asarray(position, float), np.asarray(target, float)
    forward = target - position
    distance = np.linalg.norm(forward)
    if distance < 1e-9:
        raise ValueError("look_at: camera position and target coincide")
    forward /= distance
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:
        right = np.cross(forward, fallback_up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([right, down, forward])
    pose[:3, 3] = position
    return pose


def optical_to_mujoco_quat(optical_pose: np.ndarray) -> np.ndarray:
    """MuJoCo camera quaternion (w, x, y, z) for an optical-frame pose."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, (optical_pose[:3, :3] @ MUJOCO_TO_OPTICAL).ravel())
    return quat


def camera_extrinsics(model: mujoco.MjModel, data: mujoco.MjData, camera_id: int) -> np.ndarray:
    """Optical-frame pose of a model camera in the world, from the current (forwarded) data."""
    pose = np.eye(4)
    pose[:3, :3] = data.cam_xmat[camera_id].reshape(3, 3) @ MUJOCO_TO_OPTICAL
    pose[:3, 3] = data.cam_xpos[camera_id]
    return pose


def camera_intrinsics(model: mujoco.MjModel, camera_id: int, width: int, height: int) -> PinholeIntrinsics:
    return intrinsics_from_fovy(float(model.cam_fovy[camera_id]), width, height)


class RgbdRenderer:
    """Offscreen colour + depth of one model in a single render pass.

    mujoco.Renderer reads either colour or depth per render call; reading both buffers of the same pass with
    mjr_readPixels halves the cost of an RGBD frame. Close it (or use `with`) before creating another renderer:
    with OSMesa a second live context renders garbage.
    """

    def __init__(self, model: mujoco.MjModel, width: int, height: int, hidden_groups: tuple[int, ...] = (3, 4),
                 max_depth: float = MAX_DEPTH):
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(f"render size {width}x{height} exceeds the model's offscreen buffer "
                             f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}")
        self.model, self.width, self.height = model, width, height
        self._context = mujoco.GLContext(width, height)
        self._context.make_current()
        self._mjr = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._mjr)
        self._mjr.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=2000)
        self._option = mujoco.MjvOption()
        for group in hidden_groups:
            self._option.geomgroup[group] = 0
            self._option.sitegroup[group] = 0
        for group in range(len(self._option.sitegroup)):
            self._option.sitegroup[group] = 0
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), dtype=np.uint8)
        self._raw_depth = np.empty((height, width), dtype=np.float32)
        extent = model.stat.extent
        self._near = float(model.vis.map.znear * extent)
        self._far = float(model.vis.map.zfar * extent)
        self.max_depth = max_depth

    def render(self, data: mujoco.MjData, camera_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(rgb (H, W, 3) uint8, depth (H, W) float32 metres, NaN beyond the far plane) of one camera."""
        if self._context is None:
            raise RuntimeError("RgbdRenderer.render called after close()")
        self._context.make_current()
        self._camera.fixedcamid = camera_id
        mujoco.mjv_updateScene(self.model, data, self._option, None, self._camera,
                               mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._mjr)
        mujoco.mjr_readPixels(self._rgb, self._raw_depth, self._rect, self._mjr)
        rgb = np.flipud(self._rgb).copy()
        depth = self._linear_depth(np.flipud(self._raw_depth))
        return rgb, depth

    def _linear_depth(self, raw: np.ndarray) -> np.ndarray:
        """Depth buffer (mjDEPTH_ZEROFAR: 1 at the near plane, 0 at the far plane) -> metric z-depth.

        The same conversion as mujoco.Renderer's depth mode; pixels at the far plane (no surface) or beyond
        `max_depth` (a depth camera's range) become NaN.
        """
        near, far = np.float32(self._near), np.float32(self._far)
        depth = far * near / (raw * (far - near) + near)  # float32: 0.1 mm resolution at 10 m is plenty
        depth[(raw <= 0.0) | (depth > self.max_depth)] = np.nan
        return depth

    def close(self) -> None:
        if self._context is not None:
            self._mjr.free()
            self._context.free()
            self._context = None

    def __enter__(self) -> RgbdRenderer:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
