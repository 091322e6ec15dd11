"""Object-level registration for wide baselines, with an upright prior and flip rejection.

The scene is reduced to object clusters: points above the support plane (the cell's fixed table height when
known, else the highest large horizontal RANSAC plane), coloured like the reference (shading-invariant
chromaticity), then all of them, clustered with DBSCAN (Open3D). Rotations are yaw-only (objects rest on the
table; on a known table, without a vertical offset). For each plausible cluster the reference is placed on a yaw
x translation grid over the cluster's footprint, all cells scored against the image at once (vectorised), the best
distinct cells searched locally on a finer grid, then refined with point-to-plane ICP (Open3D) re-projected to
yaw-only; where that does not reach `accept_score`, FPFH RANSAC (4-DoF) adds hypotheses; the winner's quarter
turns (those the yaw window can admit) are always compared; the winner gets a final point-to-plane, then
plane-to-plane (generalized), ICP at full resolution. The score is image-based:

    confirmed fraction (predicted points the camera sees at their depth, in their colour)
    - free-space violation (predicted points where the camera sees something farther away).

The free-space term is what rejects flips of box-like parts that still fit geometrically. Open3D's own RANSAC
estimates 6-DoF transforms and cannot take the upright constraint, so the 4-DoF search is written here.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace

import numpy as np
import open3d as o3d
from scipy.ndimage import minimum_filter
from scipy.spatial import cKDTree

from kalm_runtime.compute import parallel_map
from kalm_perception.features import compute_fpfh
from kalm_perception.geometry import (
    RGBDFrame,
    estimate_normals,
    in_image,
    invert,
    pixel_index,
    project,
    rigid,
    rotation_about_z,
    to_cloud,
    transform_points,
    world_to_pixels,
)

UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class RegistrationConfig:
    voxel: float = 0.005
    fpfh_radius: float = 0.025
    max_depth: float = 3.5
    plane_distance: float = 0.006
    plane_min_points: int = 400
    up_tolerance_deg: float = 15.0
    max_planes: int = 3
    cluster_eps: float = 0.012
    min_cluster_points: int = 60
    size_range: tuple[float, float] = (0.25, 3.0)  # cluster diagonal / reference diagonal
    max_clusters: int = 5
    yaw_steps: int = 24
    grid_step: float = 0.03
    grid_voxel: float = 0.025
    # At run time a small reference that registers under accept_score is searched again on a grid of at most its
    # diagonal over these (`scaled_grid`, `KeypointDetector.detect`).
    grid_step_diagonals: float = 10.0
    grid_voxel_diagonals: float = 12.0
    grid_keep: int = 3
    grid_margin: float = 0.035
    ransac_samples: int = 1500
    ransac_keep: int = 6
    refine_top: int = 2
    final_candidates: int = 4  # the best hypotheses ranked again at full resolution (`register`)
    inlier_distance: float = 0.01
    colour_tolerance: float = 0.3   # RGB distance in [0, 1] units
    hue_tolerance_deg: float = 12.0  # ... or both saturated and this close in hue (`colours_agree`)
    chroma_tolerance: float = 0.04  # shading-invariant colour distance for the object's points
    icp_distance: float = 0.015
    icp_iterations: int = 10
    # ICP stops once an iteration changes fitness and RMSE by less than this (relative; Open3D's default). 1e-4
    # saved 20-40 ms a cell detection at the same accuracy, but moved a Meta-World drawer demo's fusion score
    # under fuse_score (0.82 -> 0.77), and that skill missed 2 grazing views (docs/benchmarks.md).
    icp_convergence: float = 1e-6
    # The final fit's plane-to-plane (generalized ICP) stage after its point-to-plane one: at most this many
    # iterations (`icp_refine`; 0: none). Most fits had converged by the 15th of 30 (docs/benchmarks.md).
    generalized_icp_iterations: int = 15
    # The coarse pull-in ICPs (`register_to_cluster`) run on the reference at this voxel, or finer for a small
    # reference (`coarse_voxel`).
    pull_in_voxel: float = 0.025
    icp_score_drop: float = 0.1  # an ICP result scoring this much below its start is dropped (`better`)
    free_space_margin: float = 0.015
    free_space_weight: float = 1.0
    self_occlusion_margin: float = 0.03  # a reference point this far behind its own nearer surface is not scored
    min_score: float = 0.35
    min_coverage: float = 0.15
    # A cluster registered this well ends the search (clusters go largest first). 0.45 against 0.6 before: the same
    # accuracy over 30 cell views of each of the five tasks, drawer-close detection 434 -> 358 ms (docs/benchmarks.md).
    accept_score: float = 0.45
    # A demo registered at least this well adds its view to the fused reference. 0.8 against 0.5: fusing every demo
    # (the visible-surface score rates most of them above 0.5) blurs the reference, and the cell keypoints drifted
    # from 0.2 to 1.0-1.2 cm median (docs/benchmarks.md).
    fuse_score: float = 0.8
    contact_tolerance: float = 0.04  # a registration must carry the seed's contact cue this close (m)
    # At run time the object turns at most this much beyond the yaws it had across the demos (negative: any yaw).
    # Box-like objects fit their own quarter and half turns nearly as well as the truth (docs/benchmarks.md).
    yaw_margin_deg: float = 45.0
    # ... and its reference centre stays within this much (m, on the table) of where the demos had it (negative:
    # anywhere): a look-alike elsewhere in view (the arm's red links for a red button) is never tried.
    position_margin: float = 0.15
    # With a demo's contact cue, only clusters with a point within this plus the reference's diagonal of it (m).
    contact_radius: float = 0.08
    # The run-time search voxelises only the scene this far (m) beyond where the position window lets the reference
    # reach (`scene_crop`; negative: the whole view).
    crop_margin: float = 0.05


@dataclass
class ObjectCloud:
    """A (reference or scene) object cloud at registration resolution."""

    points: np.ndarray   # (N, 3) world
    colors: np.ndarray   # (N, 3) in [0, 1]
    normals: np.ndarray  # (N, 3)
    fpfh: np.ndarray     # (N, 33)
    # (N, 3) or None: normals that point out of the surface, toward the cameras that saw each point, so that faces
    # turned away from a camera can be left out of a fit (`faces_camera`). Kept apart from `normals`, which FPFH
    # and the coarse fits use as they were: orienting those changed a Meta-World drawer's fused reference.
    outward: np.ndarray | None = None
    # `coarsened` copies by voxel: a skill's reference is coarsened to the same two voxels for every cluster,
    # hypothesis and turn of every view
    _coarser: dict[float, ObjectCloud] = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def diagonal(self) -> float:
        return float(np.linalg.norm(self.points.max(axis=0) - self.points.min(axis=0)))


@dataclass
class Registration:
    transform: np.ndarray           # 4x4: reference -> scene
    score: float
    coverage: float
    free_space_violation: float
    cluster: int                    # index of the scene cluster
    alternatives: list[tuple[float, np.ndarray]] = field(default_factory=list)  # (score, transform), worse ones


def make_object_cloud(points: np.ndarray, colors: np.ndarray, config: RegistrationConfig,
                      viewpoint: np.ndarray | None = None, outward: np.ndarray | None = None) -> ObjectCloud:
    """Downsample to the registration voxel and compute normals (oriented toward `viewpoint` if given) and FPFH.
    `outward`: (N, 3) each point's normal toward the camera that saw it (views fused from several cameras); the
    cloud's `outward` normals are the estimated ones turned to agree with them, or toward `viewpoint`."""
    cloud = to_cloud(points, colors)
    if outward is not None:
        cloud.normals = o3d.utility.Vector3dVector(np.asarray(outward, dtype=np.float64))
    cloud = cloud.voxel_down_sample(config.voxel)  # averages the given normals per voxel (points as without)
    down = np.asarray(cloud.points)
    down_colors = np.asarray(cloud.colors) if cloud.has_colors() else np.full_like(down, 0.5)
    estimated = estimate_normals(down, radius=3 * config.voxel, toward=viewpoint)
    turned = None
    if outward is not None:
        turned = estimated * np.where(np.einsum("nc,nc->n", estimated, np.asarray(cloud.normals)) < 0, -1.0,
                                      1.0)[:, None]
    elif viewpoint is not None:
        turned = estimated
    return ObjectCloud(down, down_colors, estimated, compute_fpfh(down, estimated, config.fpfh_radius), turned)


def faces_camera(source: ObjectCloud, T: np.ndarray, camera: np.ndarray, tolerance: float = 0.3) -> np.ndarray:
    """Which points of a cloud placed by T face `camera` by its `outward` normals: cosine to the camera above
    -`tolerance` (faces clearly turned away go, faces seen edge-on stay); every point when it has none.

    ICP fits only these. The inside of a drawer's wall, seen by the seed from the other side, lies a wall's
    thickness behind the outside this camera sees, and pulled ICP onto it (the cell's drawer-close, 1.6 cm off in
    the views from that side). Only `register_with`'s final fit culls: culling in the coarse ICP of every
    hypothesis as well changed which hypothesis won and cost Meta-World's drawer (95 -> 77% within 2 cm;
    docs/benchmarks.md). So did a tolerance of 0.1: the demos' culled registrations fused a Meta-World drawer
    reference that then flipped in 20 of 100 new views. At 0.3 it does not (93% within 2 cm), and the cell's
    drawer-close is 0.98 cm. Leaving them out of the image score was no better and cost the lever's
    distillation."""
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
    thinned slanted faces until the cell's drawer-close no longer distilled; docs/benchmarks.md).

    crop: only its points, on the whole frame's voxel grid (`voxel_means`), so each voxel inside averages the same
    points as the whole frame's does, to the bit; only voxels cut by the crop's edge differ.
    """
    valid = frame.valid & (frame.depth < config.max_depth)
    points = frame.world_points_at(valid)
    if crop is None:
        cloud = to_cloud(points, frame.rgb[valid].astype(np.float64) / 255.0).voxel_down_sample(config.voxel)
        return np.asarray(cloud.points), np.asarray(cloud.colors)
    inside = crop.holds(points)
    pixels = valid.copy()
    pixels[valid] = inside  # the crop's pixels: their colours without gathering every valid pixel's
    # Open3D's grid corner: half a voxel below the cloud's lowest point (column by column: a reduction over the
    # rows of an (N, 3) array is several times slower)
    corner = np.array([points[:, c].min(initial=np.inf) for c in range(3)]) - np.full(3, 0.5 * config.voxel)
    return voxel_means(points[inside], frame.rgb[pixels].astype(np.float64) / 255.0, config.voxel, corner)


def voxel_means(points: np.ndarray, colors: np.ndarray, voxel: float, corner: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Mean point and colour of each voxel of the grid from `corner`, voxels in the order of their first point
    (for a frame's pixels, raster order). Hand-written: Open3D's voxel_down_sample puts its grid's corner at the
    cloud's own lowest point (a crop's grid would shift), and voxel_down_sample_and_trace, which takes a corner,
    also builds every voxel's index list (20-30 ms for a cell view's 9k voxels, against 2-4 ms here). Open3D's
    arithmetic (sums in point order, then one division), so the means are its means to the bit."""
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
    if near is None or config.crop_margin < 0:
        return None
    centre = source.points.mean(axis=0)
    reach = float(np.linalg.norm(source.points[:, :2] - centre[:2], axis=1).max(initial=0.0))
    floor = -np.inf if support_height is None else support_height + config.plane_distance - config.voxel
    return SceneCrop(np.asarray(near[0], dtype=float), float(near[1]) + reach + config.crop_margin, floor)


def ransac_plane(points: np.ndarray, threshold: float, iterations: int, rng: np.random.Generator) -> np.ndarray:
    """Plane (a, b, c, d), unit normal, with the most points within `threshold`, refitted to them by least squares.
    Hand-written instead of Open3D's `segment_plane`: that one draws from a global generator across threads, so
    the same frame gave different planes from run to run even seeded, and a distillation (the lever's verified
    count) was not repeatable."""
    triples = points[rng.integers(0, len(points), (iterations, 3))]
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    length = np.linalg.norm(normals, axis=1)
    ok = length > 1e-9
    normals, triples = normals[ok] / length[ok, None], triples[ok]
    offsets = -np.einsum("hc,hc->h", normals, triples[:, 0])
    counts = (np.abs(points @ normals.T + offsets) <= threshold).sum(axis=0)
    best = int(np.argmax(counts))
    inliers = points[np.abs(points @ normals[best] + offsets[best]) <= threshold]
    centre = inliers.mean(axis=0)
    normal = np.linalg.svd(inliers - centre, full_matrices=False)[2][-1]
    return np.append(normal, -normal @ centre)


def remove_support_planes(points: np.ndarray, config: RegistrationConfig,
                          support_height: float | None = None) -> tuple[np.ndarray, float | None]:
    """Mask of points above the support plane (table), and its height.

    A known `support_height` (the cell's table, fixed in the robot base frame) is used as it is; otherwise

    horizontal planes (normal within `up_tolerance_deg` of world up) are found with RANSAC; the support is the
    highest one holding at least 30% of the inliers of the largest (so an object's own top face never counts).
    Tilted planes (walls, object faces) are skipped in the search but kept in the cloud.
    """
    if support_height is not None:
        return points[:, 2] > support_height + config.plane_distance, support_height
    search = np.ones(len(points), dtype=bool)
    cos_tol = np.cos(np.radians(config.up_tolerance_deg))
    planes: list[tuple[int, float, np.ndarray]] = []
    rng = np.random.default_rng(0)
    for _ in range(config.max_planes + 4):
        remaining = np.nonzero(search)[0]
        if len(remaining) < config.plane_min_points:
            break
        # RANSAC on a subsample (the plane is large), inliers counted on every remaining point.
        sample = remaining if len(remaining) <= 6000 else rng.choice(remaining, 6000, replace=False)
        model = ransac_plane(points[sample], config.plane_distance, 150, rng)
        normal = model[:3]
        distance = np.abs(points[remaining] @ normal + model[3])
        inliers = remaining[distance <= config.plane_distance]
        if len(inliers) < config.plane_min_points:
            break
        search[inliers] = False
        if abs(normal @ UP) >= cos_tol:
            planes.append((len(inliers), float(np.median(points[inliers, 2])), inliers))
            if len(planes) >= config.max_planes:
                break
    if not planes:
        return np.ones(len(points), dtype=bool), None
    largest = max(count for count, _, _ in planes)
    top = max(height for count, height, _ in planes if count >= 0.3 * largest)
    return points[:, 2] > top + config.plane_distance, top


def clusters(points: np.ndarray, config: RegistrationConfig) -> list[np.ndarray]:
    """DBSCAN clusters (Open3D), largest first, as index arrays."""
    if len(points) == 0:
        return []
    labels = np.asarray(to_cloud(points).cluster_dbscan(eps=config.cluster_eps,
                                                        min_points=6, print_progress=False))
    groups = [np.nonzero(labels == label)[0] for label in range(labels.max() + 1)]
    groups = [g for g in groups if len(g) >= config.min_cluster_points]
    return sorted(groups, key=len, reverse=True)


def angle_between(a: float | np.ndarray, b: float | np.ndarray) -> np.ndarray:
    """|a - b| wrapped to [0, pi] (rad; scalars or arrays)."""
    return np.abs((np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi)


def yaw_of(R: np.ndarray) -> float:
    return float(np.arctan2(R[1, 0], R[0, 0]))


@dataclass(frozen=True)
class YawWindow:
    """Admissible registrations: yaw within `half_width` (rad) of `centre` (rad). Callable on one transform, and
    on many yaws at once (the search grid)."""

    centre: float
    half_width: float

    def allows(self, yaws: np.ndarray) -> np.ndarray:
        return angle_between(yaws, self.centre) <= self.half_width

    def __call__(self, T: np.ndarray) -> bool:
        return bool(self.allows(np.array([yaw_of(T[:3, :3])]))[0])


@dataclass(frozen=True)
class YawSymmetry:
    """The reference looks the same turned about the vertical axis through `pivot` (reference frame) by any
    yaw (`order` 0) or by multiples of 360 / `order` degrees. Its yaw cannot be seen, so registrations are
    turned, within the symmetry, to the yaw nearest a prior (`canonical`): otherwise each demo and each view
    places the keypoints at an arbitrary turn, and the policy's keypoint frame turns with them."""

    pivot: np.ndarray
    order: int

    @property
    def label(self) -> str:
        return "any yaw" if self.order == 0 else f"{self.order}-fold"

    def turns(self) -> np.ndarray:
        step = np.radians(5.0) if self.order == 0 else 2 * np.pi / self.order
        return np.arange(0.0, 2 * np.pi - 1e-9, step)


def yaw_symmetry(cloud: ObjectCloud, min_fit: float = 0.7, max_outside: float = 0.04, max_conflict: float = 0.05,
                 near: float = 0.01, far: float = 0.015, colour: float = 0.3, pivot_search: float = 0.03,
                 pivot_step: float = 0.005, search_points: int = 1500) -> YawSymmetry | None:
    """The cloud's symmetry under yaw about a vertical axis, or None.

    Turned by a symmetry, at least `min_fit` of the points land within `near` of a point of similar colour, at
    most `max_conflict` within `near` of a point of another colour, and at most `max_outside` beyond the footprint
    (plus `far`). A turned point may land on nothing, on a side the demos saw little of; one that sticks out of the
    footprint, or lands on another colour, does not (a handle turned to the back, a cap off the top's centre).
    Measured: the symmetric button boxes (cell, Meta-World) fit their turns 0.75-0.93 with 0.6-2.8% on another
    colour, the drawers and levers 0.44 at most. Continuous: every 15-degree turn qualifies; else the quarter turns
    (4-fold; of the half turn, which follows, only the colours are asked: the demos rarely see the back, and
    Meta-World's square button box fits it 0.59-0.65), the half turn (2-fold).

    The quarter turns' axis: where, within `pivot_search` of the footprint's middle (to `pivot_step / 2`, coarse
    to fine), they fit `search_points` of the points best. Not the middle itself, nor the centroid: the demos see
    some sides of an object more than others, which moves the centroid off the axis (3 cm in the cell's square
    button box), and a scrap of what the object touched (a table's rim) moves the middle (2 cm in Meta-World's
    button box). The half turn is judged about the middle: searched, its axis made the cell's drawer 2-fold (the
    top, most of what the demos saw, fits itself half-turned about an axis 2 cm off the middle, and the front
    lands on the back, which no demo saw).
    """
    low, high = cloud.points[:, :2].min(axis=0), cloud.points[:, :2].max(axis=0)
    middle = np.r_[(low + high) / 2, cloud.points[:, 2].mean()]
    tree = cKDTree(cloud.points)
    sample = cloud.points[np.linspace(0, len(cloud.points) - 1, min(search_points, len(cloud.points))).astype(int)]

    def turned(points: np.ndarray, pivot: np.ndarray, degrees: int) -> np.ndarray:
        return (points - pivot) @ rotation_about_z(np.radians(degrees)).T + pivot

    def best_pivot(turns: tuple[int, ...]) -> np.ndarray:
        def misfit(pivot: np.ndarray) -> float:  # mean gap, capped at `near`: least at the axis itself
            return max(float(np.mean(np.minimum(tree.query(turned(sample, pivot, t), distance_upper_bound=near)[0],
                                                near))) for t in turns)

        best = middle
        for step, reach in ((2 * pivot_step, pivot_search), (pivot_step / 2, pivot_step)):  # coarse, then fine
            offsets = np.arange(-reach, reach + 1e-9, step)
            pivots = [best + [dx, dy, 0.0] for dx in offsets for dy in offsets]
            best = pivots[int(np.argmin([misfit(pivot) for pivot in pivots]))]
        return best

    def qualifies(degrees: int, pivot: np.ndarray, fit: bool = True) -> bool:
        points = turned(cloud.points, pivot, degrees)
        gap, nearest = tree.query(points)
        alike = np.linalg.norm(cloud.colors[nearest] - cloud.colors, axis=1) < colour
        outside = np.any((points[:, :2] < low - far) | (points[:, :2] > high + far), axis=1)
        return (not fit or float(np.mean((gap < near) & alike)) >= min_fit) and \
            float(np.mean((gap < near) & ~alike)) <= max_conflict and float(outside.mean()) <= max_outside

    quarter = best_pivot((90, 270))
    if all(qualifies(degrees, quarter) for degrees in range(15, 360, 15)):
        return YawSymmetry(quarter, 0)
    if qualifies(90, quarter) and qualifies(270, quarter) and qualifies(180, quarter, fit=False):
        return YawSymmetry(quarter, 4)
    return YawSymmetry(middle, 2) if qualifies(180, middle) else None


def canonical(T: np.ndarray, symmetry: YawSymmetry, prefer_yaw: float) -> np.ndarray:
    """T turned about the symmetry axis by the symmetry's turn that brings its yaw nearest `prefer_yaw`. Every
    such turn looks the same, so no cue (a contact, a yaw window) can prefer one; a contact cue off the axis
    moves with the turn and is not held to."""
    return min(symmetric_poses(T, symmetry), key=lambda option: float(angle_between(yaw_of(option[:3, :3]),
                                                                                 prefer_yaw)))


def symmetric_poses(T: np.ndarray, symmetry: YawSymmetry) -> list[np.ndarray]:
    """T composed with each of the symmetry's turns (T itself first): the poses that look the same as T."""
    return [T @ rigid(rotation_about_z(turn), symmetry.pivot - rotation_about_z(turn) @ symmetry.pivot)
            for turn in symmetry.turns()]


def yaw_window(yaws_deg: list[float], margin_deg: float, min_yaws: int = 3) -> YawWindow | None:
    """The yaws within `margin_deg` of the range `yaws_deg` spans (circular); None when that leaves every yaw
    open, when margin_deg < 0, or with fewer than `min_yaws` yaws (too few demos registered to bound the turn)."""
    if margin_deg < 0 or len(yaws_deg) < min_yaws:
        return None
    yaws = np.radians(np.asarray(yaws_deg, dtype=float))
    centre = float(np.angle(np.exp(1j * yaws).mean()))
    half_width = float(angle_between(yaws, centre).max()) + np.radians(margin_deg)
    return None if half_width >= np.pi else YawWindow(centre, half_width)


def position_window(positions: list[list[float]], margin: float, min_positions: int = 3
                    ) -> tuple[np.ndarray, float] | None:
    """`register`'s `near` for run time: the centre of the demos' object positions and the farthest of them
    from it plus `margin`; None when margin < 0 or with fewer than `min_positions` positions."""
    if margin < 0 or len(positions) < min_positions:
        return None
    xyz = np.asarray(positions, dtype=float)
    centre = xyz.mean(axis=0)
    return centre, float(np.linalg.norm(xyz[:, :2] - centre[:2], axis=1).max()) + margin


def upright(T: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """Nearest yaw-only transform to T that maps `pivot` to the same place."""
    R = rotation_about_z(yaw_of(T[:3, :3]))
    target = T[:3, :3] @ pivot + T[:3, 3]
    return rigid(R, target - R @ pivot)


def yaw_rotations(yaws: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations about world z, one per yaw (rotation_about_z for many at once)."""
    c, s = np.cos(yaws), np.sin(yaws)
    R = np.zeros((len(yaws), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


def yaw_placements(yaws: np.ndarray, centres: np.ndarray, pivot: np.ndarray, base: np.ndarray | None = None
                   ) -> np.ndarray:
    """(len(yaws) * len(centres), 4, 4) transforms turning by each yaw (after `base`'s rotation) and putting
    `pivot` at each centre, yaw-major: all placements of the search grids at once."""
    R = yaw_rotations(yaws)
    if base is not None:
        R = R @ base
    transforms = np.zeros((len(yaws), len(centres), 4, 4))
    transforms[:, :, :3, :3] = R[:, None]
    transforms[:, :, :3, 3] = centres[None] - (R @ pivot)[:, None]
    transforms[:, :, 3, 3] = 1.0
    return transforms.reshape(-1, 4, 4)


def grid_hypotheses(source: ObjectCloud, target: ObjectCloud, scorer: SceneScorer, config: RegistrationConfig,
                    support_known: bool, yaw_window: YawWindow | None = None) -> list[np.ndarray]:
    """Best yaw x translation grid cells over the cluster's xy footprint, scored against the image in one
    vectorised pass (yaws inside `yaw_window` only, when given). z is kept (both rest on the same fixed table)
    or, without a known table, lowest points are aligned."""
    small = coarsened(source, config.grid_voxel)
    centre = source.points.mean(axis=0)
    dz = 0.0 if support_known else target.points[:, 2].min() - source.points[:, 2].min()
    # The object's centre lies near the cluster's footprint (a cluster merged with a neighbour is larger; seen
    # from the side it lies behind the visible face, which the local search and ICP reach from the grid's edge).
    low, high = target.points[:, :2].min(axis=0), target.points[:, :2].max(axis=0)
    gx, gy = np.meshgrid(np.arange(low[0], high[0] + config.grid_step, config.grid_step),
                         np.arange(low[1], high[1] + config.grid_step, config.grid_step), indexing="ij")
    centres = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, centre[2] + dz)], axis=1)
    yaws = np.linspace(0.0, 2 * np.pi, config.yaw_steps, endpoint=False)
    if yaw_window is not None:
        yaws = yaws[yaw_window.allows(yaws)]
        if len(yaws) == 0:
            return []
    transforms = yaw_placements(yaws, centres, centre)
    chunks = np.array_split(transforms, max(1, len(transforms) // 400))
    scores = np.concatenate(parallel_map(lambda chunk: scorer.many(small.points, small.colors, chunk,
                                                                   config.grid_margin), chunks))
    coarse = diverse(transforms, scores, centre, config.grid_keep)
    return parallel_map(lambda T: local_search(small, T, centre, scorer, config), coarse)


def local_search(small: ObjectCloud, T: np.ndarray, pivot: np.ndarray, scorer: SceneScorer,
                 config: RegistrationConfig) -> np.ndarray:
    """Best yaw/shift around T within +-1 coarse yaw step and +-1 coarse grid step, at the fine depth margin:
    a 5 x 5 x 5 grid, then a 3 x 3 x 3 grid at a quarter of its spacing around the best cell."""
    yaw_span, shift_span = 2 * np.pi / config.yaw_steps, config.grid_step
    best = T
    for _ in range(2):
        yaws = np.linspace(-yaw_span, yaw_span, 5 if best is T else 3)
        shifts = np.linspace(-shift_span, shift_span, 5 if best is T else 3)
        gx, gy = np.meshgrid(shifts, shifts, indexing="ij")
        centre = best[:3, :3] @ pivot + best[:3, 3]
        centres = centre + np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
        candidates = yaw_placements(yaws, centres, pivot, base=best[:3, :3])
        scores = scorer.many(small.points, small.colors, candidates, config.free_space_margin)
        best = candidates[int(np.argmax(scores))]
        yaw_span, shift_span = yaw_span / 4, shift_span / 4
    return best


def diverse(transforms: np.ndarray, scores: np.ndarray, pivot: np.ndarray, count: int,
            min_yaw_deg: float = 20.0, min_shift: float = 0.05) -> list[np.ndarray]:
    """The best `count` transforms, each differing from the better ones by a yaw or a shift of the pivot
    (non-maximum suppression: the best grid cells are otherwise neighbours of a single mode)."""
    kept: list[np.ndarray] = []
    for k in np.argsort(-scores):
        T = transforms[k]
        centre = T[:3, :3] @ pivot + T[:3, 3]
        distinct = True
        for other in kept:
            yaw = np.degrees(angle_between(yaw_of(T[:3, :3]), yaw_of(other[:3, :3])))
            if yaw < min_yaw_deg and np.linalg.norm(centre - (other[:3, :3] @ pivot + other[:3, 3])) < min_shift:
                distinct = False
                break
        if distinct:
            kept.append(T)
            if len(kept) >= count:
                break
    return kept


def ransac_hypotheses(source: ObjectCloud, target: ObjectCloud, config: RegistrationConfig,
                      rng: np.random.Generator) -> list[np.ndarray]:
    """4-DoF (yaw + translation) RANSAC on mutual-nearest FPFH correspondences."""
    sample = rng.choice(len(source.points), size=min(600, len(source.points)), replace=False)
    _, nearest = cKDTree(target.fpfh).query(source.fpfh[sample])
    a, b = source.points[sample], target.points[nearest]
    if len(a) < 3:
        return []
    i = rng.integers(0, len(a), config.ransac_samples)
    j = rng.integers(0, len(a), config.ransac_samples)
    da, db = a[j] - a[i], b[j] - b[i]
    len_a, len_b = np.linalg.norm(da[:, :2], axis=1), np.linalg.norm(db[:, :2], axis=1)
    ok = (len_a > 0.02) & (np.abs(len_a - len_b) < 0.01) & (np.abs(da[:, 2] - db[:, 2]) < 0.01)
    if not ok.any():
        return []
    i, j, da, db = i[ok], j[ok], da[ok], db[ok]
    yaw = np.arctan2(db[:, 1], db[:, 0]) - np.arctan2(da[:, 1], da[:, 0])
    R = yaw_rotations(yaw)
    mid_a, mid_b = (a[i] + a[j]) / 2, (b[i] + b[j]) / 2
    t = mid_b - np.einsum("hij,hj->hi", R, mid_a)
    moved = np.einsum("hij,nj->hni", R, a) + t[:, None, :]
    inliers = (np.linalg.norm(moved - b[None], axis=2) < 1.5 * config.inlier_distance).sum(axis=1)
    order = np.argsort(-inliers)[: config.ransac_keep]
    return [rigid(R[k], t[k]) for k in order]


class SceneScorer:
    """Scores a reference->scene transform against the depth and colour images of one frame.

    Each reference point that projects into the image is confirmed (the camera sees a surface of similar colour
    at its depth), occluded (something nearer hides it: neutral), or a free-space violation (the camera sees
    past it). score = confirmed fraction - free_space_weight * violation fraction.
    """

    def __init__(self, frame: RGBDFrame, config: RegistrationConfig) -> None:
        self.frame = frame
        self.config = config
        self.T_cam_world = invert(frame.T_world_cam)
        self.rgb = frame.rgb.astype(np.float32) / 255.0
        # flat copies for `many`: one gather per array instead of 2-D fancy indexing
        self._flat_depth = np.ascontiguousarray(frame.depth, dtype=np.float32).ravel()
        self._flat_rgb = self.rgb.reshape(-1, 3)
        self._scored: dict[tuple[int, bytes], tuple[ObjectCloud, tuple[float, float, float]]] = {}

    def many(self, points: np.ndarray, colors: np.ndarray, transforms: np.ndarray, margin: float) -> np.ndarray:
        """Scores of (H, 4, 4) transforms of (N, 3) points at once (the coarse search), shape (H,); `margin` is
        the depth agreement, wider than the fine one since grid cells are a few centimetres off."""
        R = (self.T_cam_world[:3, :3] @ transforms[:, :3, :3]).astype(np.float32)
        t = (transforms[:, :3, 3] @ self.T_cam_world[:3, :3].T + self.T_cam_world[:3, 3]).astype(np.float32)
        camera_points = points.astype(np.float32) @ R.transpose(0, 2, 1) + t[:, None, :]  # batched BLAS
        z = camera_points[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.rint(self.frame.K[0, 0] * camera_points[..., 0] / z + self.frame.K[0, 2])
            v = np.rint(self.frame.K[1, 1] * camera_points[..., 1] / z + self.frame.K[1, 2])
        height, width = self.frame.shape
        inside = (z > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        flat = np.where(inside, v * width + u, 0).astype(np.intp)
        seen = self._flat_depth[flat]
        behind = inside & (~np.isfinite(seen) | (seen > z + margin))
        at_depth = inside & (np.abs(seen - z) <= margin)  # NaN (no depth) compares False
        # colour is checked only where the depth agrees (the rest cannot be confirmed anyway)
        hits = np.nonzero(at_depth)
        confirmed = np.zeros_like(at_depth)
        confirmed[hits] = colours_agree(self._flat_rgb[flat[hits]], colors.astype(np.float32)[hits[1]],
                                        self.config.colour_tolerance, self.config.hue_tolerance_deg)
        inside_count = inside.sum(axis=1)
        count = np.maximum(inside_count, 1)
        score = confirmed.sum(axis=1) / count - self.config.free_space_weight * behind.sum(axis=1) / count
        return np.where(inside_count >= 0.2 * len(points), score, -1.0)

    def __call__(self, source: ObjectCloud, T: np.ndarray) -> tuple[float, float, float]:
        """(score, coverage, violation) of one transform, over the reference points the camera would see if the
        object stood there: a fused reference has faces no single view shows (seen from above, most of it), and
        counting those as unconfirmed scored a right placement under the thresholds. Remembered per (cloud,
        transform): a search scores a fifth of its placements twice (a hypothesis, then as an ICP's start)."""
        key = (id(source), np.asarray(T, dtype=float).tobytes())
        if key not in self._scored:  # the entry holds `source`, so its id is not reused while this scorer lives
            self._scored[key] = (source, self._score(source, T))
        return self._scored[key][1]

    def _score(self, source: ObjectCloud, T: np.ndarray) -> tuple[float, float, float]:
        camera_points = transform_points(self.T_cam_world, transform_points(T, source.points))
        uv = project(camera_points, self.frame.K)
        inside = in_image(self.frame, uv) & (camera_points[:, 2] > 0)
        if inside.sum() < 0.2 * len(source.points):
            return -1.0, 0.0, 1.0
        pixels = np.rint(uv[inside]).astype(int)
        predicted = camera_points[inside, 2]
        facing = ~self_occluded(pixels, predicted, self.frame, self.config)
        pixels, predicted, colors = pixels[facing], predicted[facing], source.colors[inside][facing]
        seen = self.frame.depth[pixels[:, 1], pixels[:, 0]]
        margin = self.config.free_space_margin
        behind = ~np.isfinite(seen) | (seen > predicted + margin)
        at_depth = np.isfinite(seen) & (np.abs(seen - predicted) <= margin)
        confirmed = at_depth & colours_agree(self.rgb[pixels[:, 1], pixels[:, 0]], colors,
                                             self.config.colour_tolerance, self.config.hue_tolerance_deg)
        coverage, violation = float(confirmed.mean()), float(behind.mean())
        return coverage - self.config.free_space_weight * violation, coverage, violation


def hue(colors: np.ndarray, min_saturation: float = 0.15, min_value: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Hue angle (rad) of (N, 3) colours ([0, 1]), and whether it means anything (saturated and bright enough):
    the angle in the opponent-colour plane (r - (g + b) / 2, sqrt(3) / 2 (g - b))."""
    a = colors[:, 0] - 0.5 * (colors[:, 1] + colors[:, 2])
    b = 0.8660254 * (colors[:, 1] - colors[:, 2])
    value = colors.max(axis=1)
    saturation = np.hypot(a, b) / np.maximum(value, 1e-6)
    return np.arctan2(b, a), (saturation >= min_saturation) & (value >= min_value)


def colours_agree(seen: np.ndarray, expected: np.ndarray, rgb_tolerance: float, hue_tolerance_deg: float
                  ) -> np.ndarray:
    """Whether (N, 3) seen colours ([0, 1]) match the expected ones: close in RGB, or both saturated with hues
    within `hue_tolerance_deg`. Shading, a headlight's highlight and a lit face's clipping change brightness and
    saturation, not hue: Meta-World's top faces seen from above are about 1.5 times as bright as the demos showed
    them (green 0.42, 0.64, 0.42 -> 0.75, 0.98, 0.75; red 0.76, 0, 0 -> 1.0, 0.2, 0.2), and the RGB rule alone
    scored every top-down view of them under the detection threshold."""
    difference = seen - expected
    agree = np.einsum("nc,nc->n", difference, difference) < rgb_tolerance ** 2
    if hue_tolerance_deg <= 0:
        return agree
    rest = np.flatnonzero(~agree)  # the hue only where RGB disagrees
    seen_hue, seen_coloured = hue(seen[rest])
    expected_hue, expected_coloured = hue(expected[rest])
    agree[rest] = seen_coloured & expected_coloured & (angle_between(seen_hue, expected_hue)
                                                        < np.radians(hue_tolerance_deg))
    return agree


def self_occluded(pixels: np.ndarray, depth: np.ndarray, frame: RGBDFrame, config: RegistrationConfig
                  ) -> np.ndarray:
    """Which projected reference points lie behind the reference's own nearer surface (a z-buffer of the
    points themselves, each pixel taking the nearest depth within the points' projected spacing, so the gaps
    between a near face's points do not show the far face through them)."""
    if len(depth) == 0:
        return np.zeros(0, dtype=bool)
    low = pixels.min(axis=0)
    local = pixels - low  # the z-buffer spans the points' bounding box only
    width, height = local.max(axis=0) + 1
    flat = local[:, 1] * width + local[:, 0]
    nearest = np.full(height * width, np.inf)
    np.minimum.at(nearest, flat, depth)
    spacing = frame.K[0, 0] * config.voxel / max(float(np.median(depth)), 1e-3)
    radius = int(np.clip(np.ceil(spacing), 1, 4))
    nearest = minimum_filter(nearest.reshape(height, width), size=2 * radius + 1, mode="nearest").ravel()
    return depth > nearest[flat] + config.self_occlusion_margin


def icp_refine(source: ObjectCloud, target: ObjectCloud, T: np.ndarray, config: RegistrationConfig,
               coarse: bool = False, keep_height: bool = False, camera: np.ndarray | None = None,
               final: bool = False) -> np.ndarray:
    """Open3D ICP from T, re-projected to yaw-only after each stage.

    coarse: point-to-point at 4 cm then 2 cm correspondence distance (pulls in hypotheses a few cm off);
    otherwise one point-to-plane stage at `icp_distance`, and with `final` (the winner's fit at full resolution)
    then a plane-to-plane (generalized ICP) stage at that distance. Point-to-plane leaves a slide along a face
    the camera sees flat almost free: Meta-World's lever, whose handle the views see mostly along its length,
    slid along it (the middle 90% of 100 views spread over 18 mm; 4 mm with the second stage) and its policy lost
    10 points to the oracle (docs/benchmarks.md). A plane-to-plane fit alone left the lever sliding as before.
    The second stage's covariances are flat discs about the clouds' own normals (Open3D's construction for a
    cloud with normals), not estimated over each point's 20 nearest, as Open3D does for a cloud without: that
    estimation took about half of the stage's time (`benchmarks/generalized_icp.py`, docs/benchmarks.md).
    keep_height: the object stands on a table of known height, so only x, y and yaw move (seen from the side, a
    vertical face leaves ICP free to slide it up or down). camera: only the source's points that face it at T
    take part (`faces_camera`; a source with `outward`).
    """
    registration = o3d.pipelines.registration
    pivot = source.points.mean(axis=0)
    stages = [(0.04, registration.TransformationEstimationPointToPoint()),
              (0.02, registration.TransformationEstimationPointToPoint())] if coarse else \
        [(config.icp_distance, registration.TransformationEstimationPointToPlane())]
    seen = faces_camera(source, T, camera) if camera is not None else np.ones(len(source.points), dtype=bool)
    if seen.sum() < config.min_cluster_points:
        seen[:] = True
    source_cloud, target_cloud = to_cloud(source.points[seen]), _with_normals(target)
    criteria = registration.ICPConvergenceCriteria(config.icp_convergence, config.icp_convergence,
                                                   config.icp_iterations)
    if final and not coarse and config.generalized_icp_iterations > 0:
        # With normals, Open3D builds the covariances from them (docstring); point-to-plane reads only the target's.
        source_cloud.normals = o3d.utility.Vector3dVector(source.normals[seen])
        plane_criteria = registration.ICPConvergenceCriteria(config.icp_convergence, config.icp_convergence,
                                                             config.generalized_icp_iterations)
        stages.append((config.icp_distance, registration.TransformationEstimationForGeneralizedICP()))

    def fit(distance: float, start: np.ndarray, estimation) -> np.ndarray:
        if isinstance(estimation, registration.TransformationEstimationForGeneralizedICP):
            result = registration.registration_generalized_icp(source_cloud, target_cloud, distance, start,
                                                               estimation, plane_criteria)
        else:
            result = registration.registration_icp(source_cloud, target_cloud, distance, start, estimation,
                                                   criteria)
        return np.asarray(result.transformation)

    for distance, estimation in stages:
        moved = upright(fit(distance, T, estimation), pivot)
        if keep_height:
            moved[2, 3] = T[2, 3]
        # ICP can run off on degenerate (flat) overlaps: keep the start if it jumps away.
        if np.linalg.norm(transform_points(moved, pivot) - transform_points(T, pivot)) > 2 * distance:
            break
        T = moved
    return T


def _with_normals(cloud: ObjectCloud) -> o3d.geometry.PointCloud:
    legacy = to_cloud(cloud.points)
    legacy.normals = o3d.utility.Vector3dVector(cloud.normals)
    return legacy


def coarsened(cloud: ObjectCloud, voxel: float) -> ObjectCloud:
    """The same cloud at a coarser voxel (for the many coarse ICP runs), made once per cloud and voxel."""
    if voxel not in cloud._coarser:
        legacy = to_cloud(cloud.points, cloud.colors)
        legacy.normals = o3d.utility.Vector3dVector(cloud.normals)
        down = legacy.voxel_down_sample(voxel)
        cloud._coarser[voxel] = ObjectCloud(np.asarray(down.points), np.asarray(down.colors),
                                            np.asarray(down.normals), np.zeros((len(down.points), 0), np.float32))
    return cloud._coarser[voxel]


def register_to_cluster(source: ObjectCloud, target: ObjectCloud, scorer: SceneScorer,
                        config: RegistrationConfig, rng: np.random.Generator,
                        extra: list[np.ndarray] | None = None, search: bool = True, support_known: bool = False,
                        admissible: Callable[[np.ndarray], bool] = lambda _T: True
                        ) -> list[tuple[float, float, float, np.ndarray]]:
    """Refined hypotheses for one cluster as (score, coverage, violation, T), best first, all on 1 cm clouds.

    The caller's extras and the yaw grid are scored first; the best `refine_top` get an ICP from the hypothesis
    itself and after a coarse ICP, and a new score. Only when none reaches `accept_score` are FPFH RANSAC's
    hypotheses (the target's FPFH computed here) refined the same way: over the cell's five tasks they changed no
    detection, and the target's FPFH cost 60-70 ms per view (docs/benchmarks.md). `register` refines only the
    final winner at full resolution. The pull-in runs on coarser clouds still (`pull_in_voxel`).
    """
    small_source, small_target = coarsened(source, 0.01), coarsened(target, 0.01)
    pull_voxel = coarse_voxel(source, config.pull_in_voxel, config)
    pull_source, pull_target = coarsened(source, pull_voxel), coarsened(target, pull_voxel)

    def refine(hypotheses: list[np.ndarray]) -> list[tuple[float, float, float, np.ndarray]]:
        if support_known:  # reference and scene stand on the same table: no vertical offset (the contact cues'
            hypotheses = [on_support(T) for T in hypotheses]  # and FPFH's hypotheses carry one, ICP kept it)
        hypotheses = [T for T in hypotheses if admissible(T)]  # before ranking: refinement is spent on these only
        coarse = sorted(((scorer(small_source, T)[0], k) for k, T in enumerate(hypotheses)), reverse=True)

        def from_hypothesis(k: int) -> list[tuple[float, float, float, np.ndarray]]:
            pulled_in = icp_refine(pull_source, pull_target, hypotheses[k], config, True, support_known)
            return [better(scorer, small_source, icp_refine(small_source, small_target, start, config,
                                                            keep_height=support_known), start)
                    for start in (hypotheses[k], pulled_in)]

        return [r for rs in parallel_map(from_hypothesis, [k for _, k in coarse[: config.refine_top]]) for r in rs]

    hypotheses = list(extra or [])
    if search:
        window = admissible if isinstance(admissible, YawWindow) else None
        hypotheses += grid_hypotheses(source, target, scorer, config, support_known, window)
    refined = refine(hypotheses)
    if search and max((r[0] for r in refined), default=-np.inf) < config.accept_score:
        target = replace(target, fpfh=compute_fpfh(target.points, target.normals, config.fpfh_radius))
        refined += refine(ransac_hypotheses(source, target, config, rng))
    return sorted(refined, key=lambda item: -item[0])


def on_support(T: np.ndarray) -> np.ndarray:
    """T without its vertical offset."""
    level = np.array(T, dtype=float)
    level[2, 3] = 0.0
    return level


def better(scorer: SceneScorer, source: ObjectCloud, refined: np.ndarray, start: np.ndarray
           ) -> tuple[float, float, float, np.ndarray]:
    """(score, coverage, violation, T) of the ICP result, or of its start when ICP lost the image's support
    (score lower by more than `icp_score_drop`): at grazing views ICP can slide a correct placement off the
    silhouette the image confirms. Small drops are kept: ICP's fit to the geometry is the finer one."""
    after, before = (*scorer(source, refined), refined), (*scorer(source, start), start)
    return before if after[0] < before[0] - scorer.config.icp_score_drop else after


def register(source: ObjectCloud, frame: RGBDFrame, config: RegistrationConfig | None = None,
             seed: int = 0, extra: list[np.ndarray] | None = None, search: bool = True,
             support_height: float | None = None, admissible: Callable[[np.ndarray], bool] | None = None,
             region: np.ndarray | None = None, symmetry: YawSymmetry | None = None,
             near: tuple[np.ndarray, float] | None = None, crop: SceneCrop | None = None) -> Registration | None:
    """Best registration of the reference object into `frame` (`register_with`'s options), colours matched in
    RGB; only when that scores under `accept_score` (or finds nothing), matched in RGB or hue as well
    (`colours_agree`). Hue first would cost the cell's drawer, one green in three shades that tell its faces
    apart (drawer-close 0.95 -> 1.38 cm median); RGB alone misses the faces a headlight lights (Meta-World's
    top-down views, score -0.03 at the truth)."""
    config = config or RegistrationConfig()
    options = {"seed": seed, "extra": extra, "search": search, "support_height": support_height,
               "admissible": admissible, "region": region, "symmetry": symmetry, "near": near,
               "scene": scene_cloud(frame, config, crop)}  # one scene cloud for both colour passes
    plain = register_with(source, frame, replace(config, hue_tolerance_deg=0.0), **options)
    if config.hue_tolerance_deg <= 0:
        return plain
    return retried(plain, lambda: register_with(source, frame, config, **options), config.accept_score)


def retried(first: Registration | None, again: Callable[[], Registration | None], accept_score: float
            ) -> Registration | None:
    """`first` when it scored at least `accept_score`; else the better of it and `again()` (the same search under
    other settings)."""
    if first is not None and first.score >= accept_score:
        return first
    second = again()
    return second if second is not None and (first is None or second.score > first.score) else first


def register_with(source: ObjectCloud, frame: RGBDFrame, config: RegistrationConfig,
                  seed: int = 0, extra: list[np.ndarray] | None = None, search: bool = True,
                  support_height: float | None = None, admissible: Callable[[np.ndarray], bool] | None = None,
                  region: np.ndarray | None = None, symmetry: YawSymmetry | None = None,
                  near: tuple[np.ndarray, float] | None = None,
                  scene: tuple[np.ndarray, np.ndarray] | None = None) -> Registration | None:
    """Best registration of the reference object into `frame` over all plausible clusters, or None.

    extra: caller's hypotheses (reference -> scene), tried on every cluster. search=False tries only those
    (a refinement of a known registration, e.g. after the reference grew). support_height: the table's height
    when known (skips the plane search). Clusters are tried largest first; one registered with
    `accept_score` ends the search. Hypotheses are ranked on 1 cm clouds; the best gets a final ICP and score
    at the reference's full resolution. admissible: only transforms it accepts count (e.g. those that
    carry the seed's gripper contact onto this demo's), so a flip that scores higher cannot end the search.
    region: an (H, W) image mask where the task object should be (a VLM's answer at run time): clusters seen
    inside it are tried first, most inside first. symmetry: the reference's (`yaw_symmetry`); the answer is
    turned within it to the yaw nearest the yaw window's centre (a YawWindow `admissible`) or else to no turn
    (the seed's own yaw). near: (point, radius): only clusters with a point within radius of point (on the
    table plane) are tried: where the object must be (a demo's gripper contact; at run time, where the demos
    had it), so a look-alike elsewhere (the arm's red links for a red button) is never tried. scene: the frame's
    `scene_cloud` (points, colours), when the caller has it (else made here from the whole view).
    """
    admissible = admissible or (lambda _T: True)
    rng = np.random.default_rng(seed)
    points, colors = scene if scene is not None else scene_cloud(frame, config)
    keep, _ = remove_support_planes(points, config, support_height)
    scorer = SceneScorer(frame, config)
    results: list[tuple[float, float, float, np.ndarray, int]] = []
    targets = []
    candidates = plausible_clusters(points, colors, keep, source, config, near)
    if region is not None:
        candidates = iter(in_region_first(list(candidates), points, frame, region))
    for number, index in enumerate(candidates):
        normals = estimate_normals(points[index], radius=3 * config.voxel, toward=frame.camera_position)
        # FPFH only when RANSAC runs (`register_to_cluster`)
        target = ObjectCloud(points[index], colors[index], normals, np.zeros((len(index), 0), np.float32))
        targets.append(target)
        for score, coverage, violation, T in register_to_cluster(source, target, scorer, config, rng, extra,
                                                                  search, support_height is not None, admissible):
            if admissible(T):
                results.append((score, coverage, violation, T, number))
        if results and max(r[0] for r in results) >= config.accept_score:
            break
    if search and results:
        best = max(results, key=lambda item: item[0])
        window = admissible if isinstance(admissible, YawWindow) else None
        results += [(*r, best[4]) for r in flip_alternatives(source, targets[best[4]], best[3], scorer, config,
                                                                  support_height is not None, symmetry, window)
                    if admissible(r[3])]
    if not results:
        return None
    results.sort(key=lambda item: -item[0])
    # The 1 cm clouds rank hypotheses a few hundredths apart in the wrong order at grazing views (a quarter turn
    # of the drawer won by 0.58 to 0.48 and lost by 0.45 to 0.60 at full resolution): the best few are ranked
    # again at the reference's resolution.
    finalists = results[: config.final_candidates]
    full = parallel_map(lambda r: scorer(source, r[3])[0], finalists)
    best = finalists[int(np.argmax(full))]  # the first of equals, as max() took
    number, start = best[4], best[3]
    target = around_placement(source, start, points[keep], frame, config) or targets[number]
    final_icp = replace(config, icp_iterations=3 * config.icp_iterations)  # the finest fit, for one hypothesis
    # Only this fit leaves out the faces turned away from the camera (`faces_camera`).
    fine = icp_refine(source, target, start, final_icp, keep_height=support_height is not None,
                      camera=frame.camera_position, final=True)
    score, coverage, violation, T = better(scorer, source, fine if admissible(fine) else start, start)
    if coverage < config.min_coverage:
        return None
    if symmetry is not None:
        prefer = admissible.centre if isinstance(admissible, YawWindow) else 0.0
        T = canonical(T, symmetry, prefer)
    return Registration(T, score, coverage, violation, number,
                        [(r[0], r[3]) for r in results[1:6] if r[1] >= config.min_coverage])


def around_placement(source: ObjectCloud, T: np.ndarray, points: np.ndarray, frame: RGBDFrame,
                     config: RegistrationConfig) -> ObjectCloud | None:
    """The final ICP's target: the scene points (above the support) within 2 `icp_distance` of the reference
    placed by T, with normals; None when too few. Not the winner's cluster: the caller's hypotheses are tried on
    every cluster and scored against the image, which does not depend on the cluster, so a winner can carry a
    cluster far from where it puts the object, and colour clusters can split an object into parts (Meta-World
    lever: most final ICPs found no correspondence there and kept the hypothesis' 3.75 degree yaw step). Keeping
    only points coloured like the reference was tried: no better over the cell's five tasks and the Meta-World
    drawer and lever."""
    margin = 2 * config.icp_distance
    placed = transform_points(T, source.points)
    box = np.all((points >= placed.min(axis=0) - margin) & (points <= placed.max(axis=0) + margin), axis=1)
    candidates = points[box]
    distance, _ = cKDTree(placed).query(candidates, distance_upper_bound=margin)
    near = candidates[np.isfinite(distance)]
    if len(near) < config.min_cluster_points:
        return None
    normals = estimate_normals(near, radius=3 * config.voxel, toward=frame.camera_position)
    return ObjectCloud(near, np.zeros_like(near), normals, np.zeros((len(near), 0), np.float32))


def scaled_grid(source: ObjectCloud, config: RegistrationConfig) -> RegistrationConfig:
    """`config` with the coarse search's grid step and voxel made finer for a reference under about 0.3 m across
    (at most its diagonal over `grid_step_diagonals` and `grid_voxel_diagonals`); the same config for larger ones."""
    return replace(config, grid_step=min(config.grid_step, source.diagonal / config.grid_step_diagonals),
                   grid_voxel=coarse_voxel(source, config.grid_voxel, config))


def coarse_voxel(source: ObjectCloud, voxel: float, config: RegistrationConfig) -> float:
    """`voxel`, or the reference's diagonal over `grid_voxel_diagonals` where that is finer (a small object keeps
    enough points)."""
    return min(voxel, source.diagonal / config.grid_voxel_diagonals)


def shading_invariant(colors: np.ndarray) -> np.ndarray:
    """Chromaticity (r, g, b over their sum) plus a weak log-brightness term: a face keeps its value whether it
    is lit or in shade, while grey, wood and green stay apart."""
    total = colors.sum(axis=1, keepdims=True)
    chroma = colors / np.maximum(total, 1e-3)
    return np.concatenate([chroma, 0.05 * np.log(np.maximum(total, 0.03))], axis=1)


def flip_alternatives(source: ObjectCloud, target: ObjectCloud, T: np.ndarray, scorer: SceneScorer,
                      config: RegistrationConfig, keep_height: bool = False, symmetry: YawSymmetry | None = None,
                      window: YawWindow | None = None) -> list[tuple[float, float, float, np.ndarray]]:
    """The winner turned by 90, 180 and 270 degrees about its centre and also shifted along the object's own
    axes, each searched locally and refined on 1 cm clouds. Box-like objects fit their own quarter turns well, so
    the turns are always compared explicitly; and a quarter turn that keeps the visible face in place moves an
    oblong object's centre by the difference of its half-lengths (the drawer's 7-9 cm), beyond the local search.
    Turns of the reference's own `symmetry` look the same and are not tried, nor turns that leave the yaw
    `window` by more than the local search and ICP can bring back (two coarse yaw steps): the caller drops what
    ends outside it, and at run time the demos' window rules most turns out (3-4 of the 10-13 ICPs per view)."""
    turns = [turn for turn in (0.5 * np.pi, np.pi, 1.5 * np.pi) if symmetry is None or not (
        symmetry.order == 0 or np.any(angle_between(symmetry.turns(), turn) < 1e-6))]
    if window is not None:
        reach = 2 * (2 * np.pi / config.yaw_steps)
        wider = YawWindow(window.centre, window.half_width + reach)
        turns = [turn for turn in turns if wider.allows(np.array([yaw_of(T[:3, :3]) + turn]))[0]]
    if not turns:
        return []
    pivot = source.points.mean(axis=0)
    centre = T[:3, :3] @ pivot + T[:3, 3]
    small = coarsened(source, config.grid_voxel)
    small_source, small_target = coarsened(source, 0.01), coarsened(target, 0.01)
    axes, half_lengths = footprint_axes(source.points)
    offset = abs(half_lengths[0] - half_lengths[1])
    steps = np.array([-1.0, -0.5, 0.0, 0.5, 1.0]) * offset
    world_axes = T[:3, :3] @ axes  # (3, 2): the object's footprint axes in the scene
    shifts = np.array([a * world_axes[:, 0] + b * world_axes[:, 1] for a in steps for b in steps])
    yaw_step = 2 * np.pi / config.yaw_steps

    def turned(turn: float) -> tuple[float, float, float, np.ndarray]:
        R = rotation_about_z(turn) @ T[:3, :3]
        placements = yaw_placements(np.array([-yaw_step, 0.0, yaw_step]), centre + shifts, pivot, base=R)
        scores = scorer.many(small.points, small.colors, placements, config.grid_margin)
        start = local_search(small, placements[int(np.argmax(scores))], pivot, scorer, config)
        refined = icp_refine(small_source, small_target, start, config, keep_height=keep_height)
        return better(scorer, small_source, refined, start)

    return parallel_map(turned, turns)


def footprint_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The principal axes of the points' footprint on the table, (3, 2) with zero z, and the half-lengths along
    them."""
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    _, vectors = np.linalg.eigh(np.cov(xy.T))
    projected = xy @ vectors
    half_lengths = (projected.max(axis=0) - projected.min(axis=0)) / 2
    return np.vstack([vectors, np.zeros((1, 2))]), half_lengths


def in_region_first(groups: list[np.ndarray], points: np.ndarray, frame: RGBDFrame, region: np.ndarray
                    ) -> list[np.ndarray]:
    """Clusters reordered by the share of their points that project into `region`, highest first (stable: the
    largest-first order stays among equals). Clusters outside it are kept, after the others."""
    if region.shape != frame.shape:
        raise ValueError(f"region mask {region.shape} does not match the frame's {frame.shape}")

    def inside(index: np.ndarray) -> float:
        uv = pixel_index(frame, world_to_pixels(frame, points[index]))
        return float(region[uv[:, 1], uv[:, 0]].mean())

    shares = [inside(index) for index in groups]
    return [groups[k] for k in sorted(range(len(groups)), key=lambda k: -shares[k])]


def plausible_clusters(points: np.ndarray, colors: np.ndarray, keep: np.ndarray, source: ObjectCloud,
                       config: RegistrationConfig, near: tuple[np.ndarray, float] | None = None
                       ) -> Iterator[np.ndarray]:
    """Clusters above the support, of points coloured like the reference, whose size fits the reference (and
    with a point within near's radius of its point, in x and y, when given), largest first.

    Colour first: it separates the object from a wall or tray it touches, which geometry alone merges, and the
    button's pure red from the arm's paler red (a hue rule would merge them). Then the clusters of all points
    above the support (up to `max_clusters` more; those mostly made of an earlier cluster are skipped): the
    object's own colour may not match the reference's (a red cap lit pink from above, a button seen in shade while
    the arm's red links match; Meta-World's side button, 16 of 100 views not found). A generator: `register`
    stops at the first cluster registered well, so the second clustering (40-50 ms a view in the cell) runs only
    where the coloured clusters failed.
    """
    kept = np.nonzero(keep)[0]
    distance, _ = cKDTree(shading_invariant(source.colors)).query(shading_invariant(colors[kept]),
                                                                  distance_upper_bound=config.chroma_tolerance)
    coloured = kept[np.isfinite(distance)]
    pools = [coloured, kept] if len(coloured) >= 0.3 * len(source.points) else [kept]
    chosen: list[np.ndarray] = []
    for pool in pools:
        listed = np.concatenate(chosen) if chosen else np.zeros(0, dtype=int)
        fitting = [pool[group] for group in clusters(points[pool], config)
                   if _fits(points[pool[group]], source, config, near)
                   and np.isin(pool[group], listed).mean() <= 0.5]
        for cluster in fitting[: config.max_clusters]:
            chosen.append(cluster)
            yield cluster


def _fits(cluster: np.ndarray, source: ObjectCloud, config: RegistrationConfig,
          near: tuple[np.ndarray, float] | None) -> bool:
    extent = float(np.linalg.norm(cluster.max(axis=0) - cluster.min(axis=0)))
    if not config.size_range[0] <= extent / max(source.diagonal, 1e-6) <= config.size_range[1]:
        return False
    return near is None or float(np.linalg.norm(cluster[:, :2] - near[0][:2], axis=1).min()) <= near[1]
