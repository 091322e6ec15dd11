"""The depth image as occupied points for the approach check.

depth (metres, NaN invalid) -> points in the robot base frame -> cropped to the workspace, the support surface
removed (the table is a box of its own), the robot's own body removed (it is in the image too), and the
regions around the task keypoints removed (the trajectory is meant to touch the object there). Optionally
(`robot_shadow_depth`) the space the arm hides from the camera is filled, so an object behind the arm is not
taken for free space.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import pinocchio as pin

from kalm_planner.description import FrankaModel


class PinholeIntrinsics(Protocol):
    fx: float
    fy: float
    cx: float
    cy: float


@dataclass(frozen=True)
class SceneSettings:
    """How a depth image becomes obstacle points (metres)."""

    pixel_stride: int = 2  # use every n-th row and column
    max_depth: float = 3.0  # farther pixels are ignored
    crop_lower: tuple[float, float, float] = (-0.5, -1.0, -0.05)  # base-frame box that can hold obstacles
    crop_upper: tuple[float, float, float] = (1.2, 1.0, 1.3)
    support_height: float = 0.0  # z of the surface the robot stands on
    support_clearance: float = 0.01  # points up to this height above the surface are the surface itself
    # Points this close to the robot's collision geometry at its current state are the robot itself. The
    # primitives do not cover the rendered arm everywhere: with the arm near the object (a re-plan after it
    # stopped), 3-7 of about 15000 arm pixels lay beyond 0.03 m, enough to put the re-plan's goal "in
    # collision"; none beyond 0.05 m (python -m benchmarks.robot_self_filter).
    robot_margin: float = 0.05
    keypoint_margin: float = 0.08  # radius of the sphere around each keypoint excluded from the check
    # Depth behind the arm's visible surface counted as occupied (the arm hides that space from the camera).
    # Off by default: in benchmarks/planner_bench.py a 0.15 m shadow cast by the arm at its start state onto the
    # objects turned 4 x more candidates into collisions (69 vs ~10 of 160); 0 treats hidden space as free, as a
    # plain point cloud does.
    robot_shadow_depth: float = 0.0
    resolution: float = 0.02  # octree leaf size

    def __post_init__(self) -> None:
        if self.pixel_stride < 1:
            raise ValueError(f"scene pixel_stride must be >= 1, got {self.pixel_stride}")
        for name in ("max_depth", "resolution"):
            if getattr(self, name) <= 0:
                raise ValueError(f"scene {name} must be > 0, got {getattr(self, name)}")
        for name in ("support_clearance", "robot_margin", "keypoint_margin", "robot_shadow_depth"):
            if getattr(self, name) < 0:
                raise ValueError(f"scene {name} must be >= 0, got {getattr(self, name)}")


def depth_to_points(depth_m: np.ndarray, intrinsics: PinholeIntrinsics, camera_pose: np.ndarray,
                    stride: int = 1, max_depth: float = np.inf) -> np.ndarray:
    """Back-project valid depth pixels (optical frame: x right, y down, z forward) into the base frame.

    camera_pose: 4x4 pose of the camera's optical frame in the robot base frame.
    """
    depth_m = np.asarray(depth_m, dtype=np.float32)
    if depth_m.ndim != 2 or depth_m.size == 0:
        raise ValueError(f"depth: expected a non-empty (H, W) image, got shape {depth_m.shape}")
    camera_pose = np.asarray(camera_pose, dtype=float)
    if camera_pose.shape != (4, 4) or not np.all(np.isfinite(camera_pose)):
        raise ValueError("camera_pose: expected a finite 4x4 matrix")
    rows, cols = np.mgrid[0:depth_m.shape[0]:stride, 0:depth_m.shape[1]:stride]
    z = depth_m[rows, cols]
    valid = np.isfinite(z) & (z > 0) & (z <= max_depth)
    z, u, v = z[valid].astype(float), cols[valid].astype(float), rows[valid].astype(float)
    optical = np.stack([(u - intrinsics.cx) / intrinsics.fx * z, (v - intrinsics.cy) / intrinsics.fy * z, z], 1)
    return optical @ camera_pose[:3, :3].T + camera_pose[:3, 3]


def robot_body_mask(franka: FrankaModel, q: np.ndarray, points: np.ndarray, margin: float) -> np.ndarray:
    """True for points within `margin` of the robot's sphere/cylinder/box collision primitives at q."""
    import coal

    geometry = franka.collision_model
    data = franka.model.createData()
    geometry_data = pin.GeometryData(geometry)
    pin.updateGeometryPlacements(franka.model, data, geometry, geometry_data, np.asarray(q, dtype=float))
    inside = np.zeros(len(points), dtype=bool)
    for index, obj in enumerate(geometry.geometryObjects):
        placement = geometry_data.oMg[index]
        local = (points - placement.translation) @ placement.rotation
        shape = obj.geometry
        if isinstance(shape, coal.Sphere):
            inside |= np.einsum("ij,ij->i", local, local) <= (shape.radius + margin) ** 2
        elif isinstance(shape, coal.Cylinder | coal.Capsule):
            radial = np.hypot(local[:, 0], local[:, 1])
            if isinstance(shape, coal.Capsule):
                axial = np.clip(local[:, 2], -shape.halfLength, shape.halfLength)
                inside |= np.hypot(radial, local[:, 2] - axial) <= shape.radius + margin
            else:
                inside |= (radial <= shape.radius + margin) & (np.abs(local[:, 2]) <= shape.halfLength + margin)
        elif isinstance(shape, coal.Box):
            inside |= np.all(np.abs(local) <= shape.halfSide + margin, axis=1)
        else:  # meshes: their bounding box is a conservative stand-in
            shape.computeLocalAABB()
            box = shape.aabb_local
            inside |= np.all((local >= box.min_ - margin) & (local <= box.max_ + margin), axis=1)
    return inside


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point (the voxel centre) per occupied voxel of edge `voxel`."""
    if len(points) == 0:
        return points.reshape(0, 3)
    cells = np.floor(points / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    extent = cells.max(axis=0) + 1
    keys = np.unique((cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2])
    unique_cells = np.stack([keys // (extent[1] * extent[2]), (keys // extent[2]) % extent[1], keys % extent[2]], 1)
    origin = np.floor(points.min(axis=0) / voxel)
    return (unique_cells + origin + 0.5) * voxel


def robot_shadow(robot_points: np.ndarray, camera_origin: np.ndarray, depth: float, step: float) -> np.ndarray:
    """Points along each camera ray behind the robot's visible surface, up to `depth` metres behind it: the
    space the arm hides from the camera, which may hold an object."""
    if depth <= 0 or len(robot_points) == 0:
        return np.zeros((0, 3))
    rays = robot_points - camera_origin
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    offsets = np.arange(step, depth + 1e-9, step)
    return (robot_points[:, None, :] + offsets[None, :, None] * rays[:, None, :]).reshape(-1, 3)


def scene_obstacle_points(points: np.ndarray, settings: SceneSettings, franka: FrankaModel | None = None,
                          q_robot: np.ndarray | None = None, keypoints: np.ndarray | None = None,
                          camera_origin: np.ndarray | None = None) -> np.ndarray:
    """Crop, drop the support surface, thin to half the octree resolution, replace the robot's own body at
    q_robot by its shadow (when `camera_origin` is given), and drop the keypoint regions."""
    points = _cropped(np.asarray(points, dtype=float).reshape(-1, 3), settings)
    points = voxel_downsample(points, settings.resolution / 2)
    if franka is not None and q_robot is not None and len(points):
        robot = robot_body_mask(franka, q_robot, points, settings.robot_margin)
        shadow = np.zeros((0, 3))
        if camera_origin is not None and settings.robot_shadow_depth > 0:
            shadow = robot_shadow(points[robot], np.asarray(camera_origin, dtype=float),
                                  settings.robot_shadow_depth, settings.resolution / 2)
            shadow = voxel_downsample(_cropped(shadow, settings), settings.resolution / 2)
            # the shadow keeps two octree leaves more clearance than the robot margin, so that leaf quantisation
            # and the planner's padding leave the start state itself free
            clearance = settings.robot_margin + 2 * settings.resolution
            shadow = shadow[~robot_body_mask(franka, q_robot, shadow, clearance)]
        points = np.concatenate([points[~robot], shadow])
    if keypoints is not None and len(keypoints) and len(points):
        keypoints = np.asarray(keypoints, dtype=float).reshape(-1, 3)
        squared = ((points[:, None, :] - keypoints[None, :, :]) ** 2).sum(-1).min(1)
        points = points[squared > settings.keypoint_margin ** 2]
    return points


def _cropped(points: np.ndarray, settings: SceneSettings) -> np.ndarray:
    keep = np.all((points >= settings.crop_lower) & (points <= settings.crop_upper), axis=1)
    keep &= points[:, 2] > settings.support_height + settings.support_clearance
    return points[keep]
