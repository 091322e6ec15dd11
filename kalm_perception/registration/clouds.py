"""Object and scene clouds at registration resolution: the reference's cloud, its coarser copies, the scene's
voxelised points and the run-time search's crop of them."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from kalm_perception.features import compute_fpfh
from kalm_perception.geometry import RGBDFrame, estimate_normals, to_cloud, transform_points
from kalm_perception.registration.config import RegistrationConfig


@dataclass
class ObjectCloud:
    """A (reference or scene) object cloud at registration resolution."""

    points: np.ndarray   # (N, 3) world
    colors: np.ndarray   # (N, 3) in [0, 1]
    normals: np.ndarray  # (N, 3)
    fpfh: np.ndarray     # (N, 33)
    # (N, 3) or None: normals that point out of the surface, toward the cameras that saw each point, so that faces
    # turned away from a camera can be left out of a fit (`faces_camera`). Kept apart from `normals`, which FPFH
    # and the coarse fits use unoriented, since orienting those changes a fused reference.
    outward: np.ndarray | None = None
    # `coarsened` copies by voxel: a skill's reference is coarsened to the same two voxels for every cluster,
    # hypothesis and turn of every view
    _coarser: dict[float, ObjectCloud] = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def diagonal(self) -> float:
        return float(np.linalg.norm(self.points.max(axis=0) - self.points.min(axis=0)))


def make_object_cloud(points: np.ndarray, colors: np.ndarray, config: RegistrationConfig,
                      viewpoint: np.ndarray | None = None, outward: np.ndarray | None = None) -> ObjectCloud:
    """Downsample to the registration voxel and compute normals (oriented toward `viewpoint` if given) and FPFH.
    `outward`: (N, 3) each point's normal toward the camera that saw it (views fused from several cameras); the
    cloud's `outward` normals are the estimated ones turned to agree with them, or toward `viewpoint`."""
    cloud = to_cloud(points, colors)
    if outward is not None:
        cloud.normals = o3d.utility.Vector3dVector(np.asarray(outward, dtype=np.float64))
    cloud = cloud.voxel_down_sample(config.cloud.voxel)  # averages the given normals per voxel (points as without)
    down = np.asarray(cloud.points)
    down_colors = np.asarray(cloud.colors) if cloud.has_colors() else np.full_like(down, 0.5)
    estimated = estimate_normals(down, radius=3 * config.cloud.voxel, toward=viewpoint)
    turned = None
    if outward is not None:
        turned = estimated * np.where(np.einsum("nc,nc->n", estimated, np.asarray(cloud.normals)) < 0, -1.0,
                                      1.0)[:, None]
    elif viewpoint is not None:
        turned = estimated
    return ObjectCloud(down, down_colors, estimated, compute_fpfh(down, estimated, config.cloud.fpfh_radius), turned)


def coarsened(cloud: ObjectCloud, voxel: float) -> ObjectCloud:
    """The same cloud at a coarser voxel (for the many coarse ICP runs), made once per cloud and voxel."""
    if voxel not in cloud._coarser:
        legacy = to_cloud(cloud.points, cloud.colors)
        legacy.normals = o3d.utility.Vector3dVector(cloud.normals)
        down = legacy.voxel_down_sample(voxel)
        cloud._coarser[voxel] = ObjectCloud(np.asarray(down.points), np.asarray(down.colors),
                                            np.asarray(down.normals), np.zeros((len(down.points), 0), np.float32))
    return cloud._coarser[voxel]


def faces_camera(source: ObjectCloud, T: np.ndarray, camera: np.ndarray, tolerance: float = 0.3) -> np.ndarray:
    """Which points of a cloud placed by T face `camera` by its `outward` normals: cosine to the camera above
    -`tolerance` (faces clearly turned away go, faces seen edge-on stay); every point when it has none.

    The final ICP fits only these: the inside of a drawer's wall, seen by the seed from the other side, lies a
    wall's thickness behind the outside this camera sees and would pull ICP onto it. Only `register_with`'s final
    fit culls, since culling in every hypothesis' coarse ICP changes which hypothesis wins; a stricter tolerance
    fuses references that flip in new views; the image score does not cull, which would cost distillations."""
    if source.outward is None:
        return np.ones(len(source.points), dtype=bool)
    placed = transform_points(T, source.points)
    to_camera = camera - placed
    cosine = np.einsum("nc,nc->n", source.outward @ T[:3, :3].T, to_camera) / np.maximum(
        np.linalg.norm(to_camera, axis=1), 1e-9)
    return cosine > -tolerance


@dataclass(frozen=True)
class SceneCrop:
    """The part of a view the run-time search voxelises (`scene_crop`): a vertical cylinder about `centre` (x, y)
    and, when the table's height is known, nothing under `floor` (m)."""
    centre: np.ndarray
    radius: float
    floor: float = -np.inf

    def holds(self, points: np.ndarray) -> np.ndarray:
        dx, dy = points[:, 0] - self.centre[0], points[:, 1] - self.centre[1]
        return (dx * dx + dy * dy <= self.radius ** 2) & (points[:, 2] >= self.floor)


def scene_cloud(frame: RGBDFrame, config: RegistrationConfig, crop: SceneCrop | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Voxel-downsampled world points and colours ([0, 1]) of a frame, from every valid pixel (sampling fewer
    thins slanted faces out of the clouds).

    crop: only its points, on the whole frame's voxel grid (`voxel_means`), so each voxel inside averages the same
    points as the whole frame's does, to the bit; only voxels cut by the crop's edge differ.
    """
    valid = frame.valid & (frame.depth < config.cloud.max_depth)
    points = frame.world_points_at(valid)
    if crop is None:
        cloud = to_cloud(points, frame.rgb[valid].astype(np.float64) / 255.0).voxel_down_sample(config.cloud.voxel)
        return np.asarray(cloud.points), np.asarray(cloud.colors)
    inside = crop.holds(points)
    pixels = valid.copy()
    pixels[valid] = inside  # the crop's pixels: their colours without gathering every valid pixel's
    # Open3D's grid corner: half a voxel below the cloud's lowest point (column by column: a reduction over the
    # rows of an (N, 3) array is several times slower)
    corner = np.array([points[:, c].min(initial=np.inf) for c in range(3)]) - np.full(3, 0.5 * config.cloud.voxel)
    return voxel_means(points[inside], frame.rgb[pixels].astype(np.float64) / 255.0, config.cloud.voxel, corner)


def voxel_means(points: np.ndarray, colors: np.ndarray, voxel: float, corner: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Mean point and colour of each voxel of the grid from `corner`, voxels in the order of their first point
    (for a frame's pixels, raster order). Hand-written: Open3D's voxel_down_sample puts its grid's corner at the
    cloud's own lowest point (a crop's grid would shift), and voxel_down_sample_and_trace, which takes a corner,
    also builds every voxel's index list, several times slower. Open3D's arithmetic (sums in point order, then one
    division), so the means are its means to the bit."""
    if len(points) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    keys = np.floor((points - corner) / voxel).astype(np.int64)
    span = keys.max(axis=0) + 1
    _, first, inverse = np.unique((keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2],
                                  return_index=True, return_inverse=True)
    slot = np.argsort(np.argsort(first))[inverse.ravel()]  # each point's voxel, numbered in first-point order
    count = np.bincount(slot)[:, None]

    def mean(values: np.ndarray) -> np.ndarray:
        return np.stack([np.bincount(slot, weights=values[:, c]) for c in range(3)], axis=1) / count

    return mean(points), mean(colors)


def scene_crop(near: tuple[np.ndarray, float] | None, source: ObjectCloud, config: RegistrationConfig,
               support_height: float | None = None) -> SceneCrop | None:
    """The run-time search's part of the scene: the table-plane disc holding every point of the reference with its
    centre within `near` (the demos' position window), widened by `crop_margin`; with the table's height known,
    nothing a voxel or more under the height `remove_support_planes` keeps points above (a voxel's points span
    less than a voxel, so every voxel it keeps is whole). The rest of a view (floor, walls, the table top, the
    arm's base: nine in ten of a cell view's voxels) cannot hold the object.
    None (the whole view) without a window or with `crop_margin` < 0."""
    if near is None or config.windows.crop_margin < 0:
        return None
    centre = source.points.mean(axis=0)
    reach = float(np.linalg.norm(source.points[:, :2] - centre[:2], axis=1).max(initial=0.0))
    floor = -np.inf if support_height is None else support_height + config.support.plane_distance - config.cloud.voxel
    return SceneCrop(np.asarray(near[0], dtype=float), float(near[1]) + reach + config.windows.crop_margin, floor)
