"""RGBD frames and the geometry around them: back-projection, projection, Open3D point clouds.

Conventions: camera optical frame (x right, y down, z forward); `T_world_cam` is the 4x4 pose of that frame in
the world (robot base) frame, whose z axis points up (against gravity). Depth is float32 metres, NaN where
invalid.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d


class FrameError(ValueError):
    """An RGBD frame that cannot be used; the message names the offending part."""


@dataclass
class RGBDFrame:
    rgb: np.ndarray          # (H, W, 3) uint8
    depth: np.ndarray        # (H, W) float32 metres, NaN where invalid
    K: np.ndarray            # (3, 3) pinhole intrinsics
    T_world_cam: np.ndarray = field(default_factory=lambda: np.eye(4))
    name: str = "frame"      # used in error messages and reports

    def __post_init__(self) -> None:
        self.rgb = np.asarray(self.rgb)
        self.depth = np.asarray(self.depth, dtype=np.float32)
        self.K = np.asarray(self.K, dtype=float)
        self.T_world_cam = np.asarray(self.T_world_cam, dtype=float)
        validate_frame(self)

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth.shape[0], self.depth.shape[1]

    @property
    def valid(self) -> np.ndarray:
        return np.isfinite(self.depth) & (self.depth > 0)

    def points_camera(self) -> np.ndarray:
        """(H, W, 3) points in the camera frame (NaN where depth is invalid)."""
        return backproject(self.depth, self.K)

    def points_world(self) -> np.ndarray:
        """(H, W, 3) points in the world frame (NaN where depth is invalid)."""
        return transform_points(self.T_world_cam, self.points_camera())

    def world_points_at(self, mask: np.ndarray) -> np.ndarray:
        """(N, 3) world points of the pixels in an (H, W) mask, in raster order: `points_world()[mask]` to
        rounding, computed for those pixels only and one coordinate at a time (a whole frame's 300k points in a
        third of the time of `transform_points`' (N, 3) @ (3, 3) product, whose BLAS call is slow for three
        columns)."""
        v, u = np.nonzero(mask)
        camera = backproject(self.depth, self.K, np.stack([u, v], axis=1))
        x, y, z = camera[:, 0], camera[:, 1], camera[:, 2]
        T = self.T_world_cam
        return np.stack([T[row, 0] * x + T[row, 1] * y + T[row, 2] * z + T[row, 3] for row in range(3)], axis=1)

    @property
    def camera_position(self) -> np.ndarray:
        return self.T_world_cam[:3, 3].copy()


def validate_frame(frame: RGBDFrame) -> None:
    """Raise FrameError naming the problem (shape, size mismatch, no valid depth, bad intrinsics)."""
    rgb, depth = frame.rgb, frame.depth
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise FrameError(f"{frame.name}: colour must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if depth.ndim != 2:
        raise FrameError(f"{frame.name}: depth must be (H, W), got {depth.shape}")
    if rgb.shape[:2] != depth.shape:
        raise FrameError(f"{frame.name}: colour {rgb.shape[1]}x{rgb.shape[0]} and depth "
                         f"{depth.shape[1]}x{depth.shape[0]} differ in size (is depth aligned to colour?)")
    if frame.K.shape != (3, 3) or not np.all(np.isfinite(frame.K)) or frame.K[0, 0] <= 0 or frame.K[1, 1] <= 0:
        raise FrameError(f"{frame.name}: intrinsics K is not a valid pinhole matrix: {frame.K.tolist()}")
    if frame.T_world_cam.shape != (4, 4) or not np.all(np.isfinite(frame.T_world_cam)):
        raise FrameError(f"{frame.name}: T_world_cam must be a finite 4x4 matrix")
    valid = np.isfinite(depth) & (depth > 0)
    if not valid.any():
        raise FrameError(f"{frame.name}: depth has no valid pixel (all zero, NaN or inf)")


def backproject(depth: np.ndarray, K: np.ndarray, pixels: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points of every pixel (H, W, 3), or of `pixels` ((N, 2) as (u, v)) -> (N, 3)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if pixels is None:
        v, u = np.indices(depth.shape, dtype=np.float32)
        z = depth
    else:
        pixels = np.asarray(pixels)
        u, v = pixels[:, 0].astype(np.float32), pixels[:, 1].astype(np.float32)
        z = depth[pixels[:, 1].astype(int), pixels[:, 0].astype(int)]
    z = np.where(np.isfinite(z) & (z > 0), z, np.nan).astype(np.float32)
    return np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=-1)


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points -> (N, 2) pixel coordinates (u, v) as floats (NaN behind the camera)."""
    points_cam = np.asarray(points_cam, dtype=float)
    z = points_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * points_cam[:, 0] / z + K[0, 2]
        v = K[1, 1] * points_cam[:, 1] / z + K[1, 2]
    uv = np.stack([u, v], axis=1)
    uv[z <= 0] = np.nan
    return uv


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to points of shape (..., 3)."""
    points = np.asarray(points)
    return points @ T[:3, :3].T + T[:3, 3]


def invert(T: np.ndarray) -> np.ndarray:
    inverse = np.eye(4)
    inverse[:3, :3] = T[:3, :3].T
    inverse[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return inverse


def world_to_pixels(frame: RGBDFrame, points_world: np.ndarray) -> np.ndarray:
    """(N, 3) world points -> (N, 2) pixel coordinates in `frame`."""
    return project(transform_points(invert(frame.T_world_cam), np.atleast_2d(points_world)), frame.K)


def pixel_index(frame: RGBDFrame, uv: np.ndarray) -> np.ndarray:
    """Round (N, 2) float pixels to integer (N, 2) (u, v), clipped to the image."""
    height, width = frame.shape
    uv = np.nan_to_num(np.asarray(uv, dtype=float), nan=-1.0)
    rounded = np.rint(uv).astype(int)
    rounded[:, 0] = np.clip(rounded[:, 0], 0, width - 1)
    rounded[:, 1] = np.clip(rounded[:, 1], 0, height - 1)
    return rounded


def in_image(frame: RGBDFrame, uv: np.ndarray) -> np.ndarray:
    height, width = frame.shape
    uv = np.asarray(uv, dtype=float)
    return np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] <= width - 1) & (uv[:, 1] >= 0) & \
        (uv[:, 1] <= height - 1)


def seen_at(frame: RGBDFrame, points_world: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Per (N, 3) world point, what `frame` sees along its ray: a surface within `margin` of it (`surface`), or
    past it, so nothing is there (`free`). Neither where the point is out of view, without depth or hidden
    behind something nearer."""
    camera = transform_points(invert(frame.T_world_cam), np.atleast_2d(points_world))
    uv = project(camera, frame.K)
    inside = in_image(frame, uv) & (camera[:, 2] > 0)
    seen = np.full(len(camera), np.nan)
    pixels = np.rint(uv[inside]).astype(int)
    seen[inside] = frame.depth[pixels[:, 1], pixels[:, 0]]
    with np.errstate(invalid="ignore"):
        surface = np.abs(seen - camera[:, 2]) <= margin
        free = seen > camera[:, 2] + margin
    return surface, free


def to_cloud(points: np.ndarray, colors: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    """Legacy Open3D cloud from (N, 3) points and optional (N, 3) uint8 or [0, 1] colours."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if colors is not None:
        colors = np.asarray(colors, dtype=np.float64)
        cloud.colors = o3d.utility.Vector3dVector(colors / 255.0 if colors.max(initial=0) > 1.0 else colors)
    return cloud


def to_tensor_cloud(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.t.geometry.PointCloud:
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.asarray(points, dtype=np.float32)))
    if normals is not None:
        cloud.point.normals = o3d.core.Tensor(np.asarray(normals, dtype=np.float32))
    return cloud


def estimate_normals(points: np.ndarray, radius: float, toward: np.ndarray | None = None) -> np.ndarray:
    """Unit normals of (N, 3) points (Open3D hybrid KNN/radius search), oriented toward a viewpoint if given."""
    cloud = to_cloud(points)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
    if toward is not None:
        cloud.orient_normals_towards_camera_location(np.asarray(toward, dtype=np.float64))
    return np.asarray(cloud.normals)


def farthest_points(points: np.ndarray, count: int) -> np.ndarray:
    """Indices of `count` points chosen by farthest point sampling (Open3D), first point included."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) <= count:
        return np.arange(len(points))
    sampled = to_cloud(points).farthest_point_down_sample(count)
    chosen = np.asarray(sampled.points)
    # FPS returns coordinates, not indices: map back exactly (every sampled point is one of the inputs).
    from scipy.spatial import cKDTree

    _, index = cKDTree(points).query(chosen)
    return np.asarray(index, dtype=int)


def rotation_about_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def rigid_fit(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The 4x4 rigid transform taking (N >= 3, 3) `source` points onto `target` in the least-squares sense
    (Kabsch, by scipy's `Rotation.align_vectors`)."""
    from scipy.spatial.transform import Rotation

    source, target = np.asarray(source, dtype=float), np.asarray(target, dtype=float)
    rotation, _ = Rotation.align_vectors(target - target.mean(axis=0), source - source.mean(axis=0))
    R = rotation.as_matrix()
    return rigid(R, target.mean(axis=0) - R @ source.mean(axis=0))


def view_angle_deg(T_world_cam_a: np.ndarray, T_world_cam_b: np.ndarray, target: np.ndarray) -> float:
    """Angle between the directions from `target` to two camera centres (degrees)."""
    a = T_world_cam_a[:3, 3] - target
    b = T_world_cam_b[:3, 3] - target
    cos = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
