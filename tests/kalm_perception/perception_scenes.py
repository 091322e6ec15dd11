"""Synthetic RGBD scenes for the perception tests: coloured boxes on a table, ray cast with Open3D."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from kalm_perception.geometry import RGBDFrame, rigid, rotation_about_z

WIDTH, HEIGHT = 160, 120
K = np.array([[140.0, 0, (WIDTH - 1) / 2], [0, 140.0, (HEIGHT - 1) / 2], [0, 0, 1]])


@dataclass
class Part:
    size: tuple[float, float, float]
    offset: tuple[float, float, float]  # min corner in the object frame
    colour: tuple[int, int, int]


# An L-shaped object with a handle: no symmetry, so its pose is unique.
OBJECT = [Part((0.16, 0.10, 0.10), (-0.08, -0.05, 0.0), (60, 180, 75)),
          Part((0.06, 0.10, 0.08), (0.08, -0.05, 0.0), (0, 130, 200)),
          Part((0.06, 0.02, 0.02), (-0.03, -0.07, 0.05), (240, 240, 240))]
TABLE_COLOUR = (150, 110, 70)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Optical-frame camera pose (z forward, y down) looking from eye to target with world z up."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return rigid(np.stack([x, y, z], axis=1), eye)


def orbit(azimuth_deg: float, elevation_deg: float, distance: float = 0.8,
          target: tuple[float, float, float] = (0.0, 0.0, 0.05)) -> np.ndarray:
    target = np.asarray(target, dtype=float)
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    eye = target + distance * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    return look_at(eye, target)


def object_pose(yaw_deg: float = 0.0, xy: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    return rigid(rotation_about_z(np.radians(yaw_deg)), np.array([xy[0], xy[1], 0.0]))


def render(T_world_cam: np.ndarray, T_world_object: np.ndarray, parts: list[Part] = OBJECT,
           name: str = "synthetic", clutter: list[Part] = ()) -> tuple[RGBDFrame, np.ndarray]:
    """RGBD frame and (H, W, 3) object-frame coordinates of every pixel (NaN off the object).

    `clutter` boxes are placed in world coordinates (they are not part of the object).
    """
    scene = o3d.t.geometry.RaycastingScene()
    colours = []
    for part in parts:
        box = o3d.geometry.TriangleMesh.create_box(*part.size)
        box.translate(part.offset)
        box.transform(T_world_object)
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box))
        colours.append(part.colour)
    parts = list(parts)
    for part in clutter:
        box = o3d.geometry.TriangleMesh.create_box(*part.size)
        box.translate(part.offset)
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box))
        colours.append(part.colour)
    object_count = len(parts)
    table = o3d.geometry.TriangleMesh.create_box(1.6, 1.6, 0.02)
    table.translate((-0.8, -0.8, -0.02))
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(table))
    colours.append(TABLE_COLOUR)
    extrinsic = np.linalg.inv(T_world_cam)
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(K), o3d.core.Tensor(extrinsic), WIDTH, HEIGHT)
    hits = scene.cast_rays(rays)
    t = hits["t_hit"].numpy()
    geometry = hits["geometry_ids"].numpy().astype(np.int64)
    ray = rays.numpy()
    valid = np.isfinite(t)
    points = ray[..., :3] + ray[..., 3:] * np.where(valid, t, 0.0)[..., None]
    camera_points = (points - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
    depth = np.where(valid, camera_points[..., 2], np.nan).astype(np.float32)
    rgb = np.zeros((HEIGHT, WIDTH, 3), dtype=np.uint8)
    palette = np.array(colours, dtype=np.uint8)
    rgb[valid] = palette[np.clip(geometry[valid], 0, len(palette) - 1)]
    local = np.full((HEIGHT, WIDTH, 3), np.nan)
    on_object = valid & (geometry < object_count)
    inverse = np.linalg.inv(T_world_object)
    local[on_object] = points[on_object] @ inverse[:3, :3].T + inverse[:3, 3]
    return RGBDFrame(rgb, depth, K, T_world_cam, name=name), local


def descriptor_field(local: np.ndarray, dim: int = 16, seed: int = 0, frequency: float = 40.0) -> np.ndarray:
    """(H, W, dim) unit descriptors that depend only on object-frame position (view invariant by design)."""
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(3, dim)) * frequency
    phases = rng.uniform(0, 2 * np.pi, dim)
    values = np.cos(np.nan_to_num(local) @ directions + phases)
    values[~np.isfinite(local).all(axis=2)] = rng.normal(size=dim)  # background: one arbitrary descriptor
    return values / np.linalg.norm(values, axis=2, keepdims=True)


def copy_at(xy: tuple[float, float], parts: list[Part] = OBJECT) -> list[Part]:
    """A second, unrotated copy of the object at `xy`, as world-placed clutter for `render`."""
    return [Part(p.size, (p.offset[0] + xy[0], p.offset[1] + xy[1], p.offset[2]), p.colour) for p in parts]


def clutter_mask(frame: RGBDFrame, local: np.ndarray) -> np.ndarray:
    """Pixels above the table that are not the object (`local` from `render`): the clutter."""
    above = frame.valid & (np.nan_to_num(frame.points_world()[..., 2], nan=-1.0) > 0.004)
    return above & ~np.isfinite(local).all(axis=2)
