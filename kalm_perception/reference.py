"""The skill's reference object cloud: the seeding demo's object, fused with the other demos' views.

The object in the seeding frame is the scene cluster (above the support plane) that holds most of the chosen
mask. Each further demo is registered to the growing reference (object-level registration, plus hypotheses
from the demos' contact points when known: the gripper touches the same part in every demo), and when the fit
is good its object cluster is mapped back and added. The per-demo transforms are kept for verification.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from kalm_perception.geometry import (
    RGBDFrame,
    estimate_normals,
    invert,
    rigid,
    rotation_about_z,
    seen_at,
    transform_points,
)
from kalm_perception.registration.clouds import ObjectCloud, make_object_cloud, scene_cloud
from kalm_perception.registration.config import RegistrationConfig
from kalm_perception.registration.scene import clusters, remove_support_planes
from kalm_perception.registration.search import SearchConstraints, register

# DBSCAN radius that keeps an object in one piece (detection clusters finer: `ClusterConfig.cluster_eps`).
OBJECT_EPS = 0.025


@dataclass
class FusedReference:
    cloud: ObjectCloud
    transforms: list[np.ndarray | None]     # reference -> demo i (None where registration failed)
    scores: list[float]
    fused_demos: list[int] = field(default_factory=list)
    support_height: float | None = None


def _diagonal(points: np.ndarray) -> float:
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def on_support(frame: RGBDFrame, masks: list[np.ndarray], support: float | None, config: RegistrationConfig,
               fraction: float = 0.5) -> list[bool]:
    """Per mask: whether at least `fraction` of its valid-depth pixels lie on the support plane at height
    `support` (the table), so that it is not an object (keypoints there are table keypoints, and the table, a
    rectangle, looks the same half-turned). All False when no support plane is known."""
    if support is None:
        return [False] * len(masks)
    heights = frame.points_world()[..., 2]
    flags = []
    for mask in masks:
        z = heights[mask & frame.valid]
        flags.append(bool(len(z)) and float(np.mean(z <= support + config.support.plane_distance)) >= fraction)
    return flags


def object_extent(frame: RGBDFrame, point: np.ndarray, config: RegistrationConfig, radius: float = 0.03,
                  max_diagonal: float = 0.8) -> float | None:
    """Diagonal (m) of the object at `point` (a demo's contact) as `object_points` cuts it from `frame`, or None
    when it is one piece with what it touches there (the arm, a table's rim: larger than `max_diagonal`)."""
    near = np.linalg.norm(np.nan_to_num(frame.points_world() - point, nan=np.inf), axis=-1) < radius
    if not (near & frame.valid).any():
        return None
    diagonal = _diagonal(object_points(frame, near, config, max_diagonal=max_diagonal)[0])
    return diagonal if diagonal <= max_diagonal else None


def object_points(frame: RGBDFrame, mask: np.ndarray, config: RegistrationConfig, merge_distance: float = 0.05,
                  max_diagonal: float = 0.8, object_eps: float = OBJECT_EPS, support_height: float | None = None,
                  scene: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, float | None]:
    """World points and colours of the object holding `mask`, and the support height (`support_height` when
    the caller already found it, else found here). scene: the frame's `scene_cloud`, when the caller has it.

    The object is the cluster (above the support plane) that holds most of the mask, grown by the clusters
    within `merge_distance` of it while its diagonal stays under `max_diagonal`: a part seen detached from its
    body (a handle in front of a drawer) still brings the body along, which registration needs.
    """
    points, colors = scene if scene is not None else scene_cloud(frame, config)
    keep, support = remove_support_planes(points, config, support_height)
    mask_points = frame.points_world()[mask & frame.valid]
    if len(mask_points) == 0:
        raise ValueError(f"{frame.name}: the chosen mask has no pixel with valid depth")
    kept = np.nonzero(keep)[0]
    coarse = object_clusters(config, object_eps)
    groups = [kept[g] for g in clusters(points[kept], coarse)] if len(kept) else []
    tree = cKDTree(mask_points)
    overlaps = [int(np.isfinite(tree.query(points[g], distance_upper_bound=config.cloud.voxel * 1.5)[0]).sum())
                for g in groups]
    if not groups or max(overlaps) == 0:
        return mask_points, frame.rgb[mask & frame.valid].astype(float) / 255.0, support
    chosen = [int(np.argmax(overlaps))]
    grown = True
    while grown:
        grown = False
        current = cKDTree(points[np.concatenate([groups[k] for k in chosen])])
        for k, group in enumerate(groups):
            if k in chosen:
                continue
            near = np.isfinite(current.query(points[group], distance_upper_bound=merge_distance)[0]).any()
            union = points[np.concatenate([groups[j] for j in chosen] + [group])]
            if near and _diagonal(union) <= max_diagonal:
                chosen.append(k)
                grown = True
                break
    index = np.concatenate([groups[k] for k in chosen])
    return points[index], colors[index], support


def object_clusters(config: RegistrationConfig, object_eps: float) -> RegistrationConfig:
    """`config` clustering at `object_eps` (an object in one piece)."""
    return replace(config, clusters=replace(config.clusters, cluster_eps=object_eps))


def contact_hypotheses(contact_reference: np.ndarray, contact_demo: np.ndarray, steps: int = 24) -> list[np.ndarray]:
    """Yaw-grid transforms that map the reference contact point onto the demo's."""
    out = []
    for yaw in np.linspace(0, 2 * np.pi, steps, endpoint=False):
        R = rotation_about_z(yaw)
        out.append(rigid(R, contact_demo - R @ contact_reference))
    return out


def fuse_reference(frames: list[RGBDFrame], seed_points: np.ndarray, seed_colors: np.ndarray,
                   config: RegistrationConfig, contacts: list[np.ndarray | None] | None = None,
                   progress=None, support_height: float | None = None,
                   bound_margin: float = 0.05) -> FusedReference:
    """Register demos 1..N-1 in order to the growing reference and add those registered at least
    `config.acceptance.fuse_score` well.

    With contacts (where each demo's gripper touched the scene: the same part of the object in every demo), a
    registration must carry the seed's contact onto the demo's within `config.windows.contact_tolerance`; this
    rejects the 90/180-degree flips that fit the geometry equally well.
    """
    contacts = contacts or [None] * len(frames)
    # Each view's normals toward its own camera make the fused cloud's `outward` normals (`faces_camera`).
    points, colors = [seed_points], [seed_colors]
    normals = [estimate_normals(seed_points, 3 * config.cloud.voxel, toward=frames[0].camera_position)]
    cloud = make_object_cloud(seed_points, seed_colors, config, frames[0].camera_position)
    # New views may complete the seed's object, not grow it: a box around the seed object bounds what is added.
    bounds = (seed_points.min(axis=0) - bound_margin, seed_points.max(axis=0) + bound_margin)
    transforms: list[np.ndarray | None] = [np.eye(4)]
    scores = [1.0]
    fused = [0]
    for i in range(1, len(frames)):
        extra, admissible, near = None, None, None
        if contacts[0] is not None and contacts[i] is not None:
            extra = contact_hypotheses(contacts[0], contacts[i])
            admissible = carries_contact(contacts[0], contacts[i], config.windows.contact_tolerance)
            near = near_contact(contacts[i], cloud, config)
        constraints = SearchConstraints(extra=extra, support_height=support_height, admissible=admissible, near=near)
        result = register(cloud, frames[i], config, constraints, seed=i)
        if progress is not None:
            progress(i)
        if result is None:
            transforms.append(None)
            scores.append(0.0)
            continue
        transforms.append(result.transform)
        scores.append(result.score)
        if result.score < config.acceptance.fuse_score:
            continue
        demo_points, demo_colors = _explained_cluster(frames[i], result.transform, cloud, bounds, config,
                                                      support_height)
        demo_points, demo_colors = _drop_static(demo_points, demo_colors, result.transform, frames[0], config)
        if len(demo_points):
            back = invert(result.transform)
            points.append(transform_points(back, demo_points))
            colors.append(demo_colors)
            demo_normals = estimate_normals(demo_points, 3 * config.cloud.voxel, toward=frames[i].camera_position)
            normals.append(demo_normals @ back[:3, :3].T)
            cloud = make_object_cloud(np.concatenate(points), np.concatenate(colors), config,
                                      outward=np.concatenate(normals))
            fused.append(i)
    return FusedReference(cloud, transforms, scores, fused, support_height)


def near_contact(contact: np.ndarray, cloud: ObjectCloud, config: RegistrationConfig) -> tuple[np.ndarray, float]:
    """`register`'s `near` for a demo with a contact cue: the object lies within its own diagonal of the cue, plus
    `contact_radius` (a cue is where the gripper came nearest, a few centimetres off the surface at most)."""
    return contact, config.windows.contact_radius + cloud.diagonal


def carries_contact(seed_contact: np.ndarray, demo_contact: np.ndarray, tolerance: float
                    ) -> Callable[[np.ndarray], bool]:
    """Whether a seed -> demo transform maps the seed's gripper contact within `tolerance` of the demo's."""
    return lambda T: bool(np.linalg.norm(transform_points(T, seed_contact[None])[0] - demo_contact) <= tolerance)


def _drop_static(points: np.ndarray, colors: np.ndarray, T: np.ndarray, seed: RGBDFrame,
                 config: RegistrationConfig, min_motion: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Drop points that the seed frame also sees at the same world position although the object moved there
    by more than `min_motion`: what stayed put (a wall, a tray the object touches) is background."""
    if len(points) == 0:
        return points, colors
    moved = np.linalg.norm(transform_points(invert(T), points) - points, axis=1) > min_motion
    static = seen_at(seed, points, config.scoring.free_space_margin)[0] & moved
    return points[~static], colors[~static]


def _explained_cluster(frame: RGBDFrame, T: np.ndarray, cloud: ObjectCloud,
                       bounds: tuple[np.ndarray, np.ndarray], config: RegistrationConfig,
                       support_height: float | None = None, object_eps: float = OBJECT_EPS
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The demo's cluster that the registered reference overlaps most (new geometry comes with it)."""
    points, colors = scene_cloud(frame, config)
    keep, _ = remove_support_planes(points, config, support_height)
    kept = np.nonzero(keep)[0]
    moved = cKDTree(transform_points(T, cloud.points))
    best, best_overlap = None, 0
    for group in clusters(points[kept], object_clusters(config, object_eps)):
        index = kept[group]
        distance, _ = moved.query(points[index], distance_upper_bound=config.ransac.inlier_distance)
        overlap = int(np.isfinite(distance).sum())
        if overlap > best_overlap:
            best, best_overlap = index, overlap
    if best is None or best_overlap < 0.2 * len(cloud.points) * 0.3:
        return np.zeros((0, 3)), np.zeros((0, 3))
    # The cluster may be merged with what the object touches: keep what lies within `bounds` (reference frame).
    back = transform_points(invert(T), points[best])
    inside = np.all((back >= bounds[0]) & (back <= bounds[1]), axis=1)
    return points[best][inside], colors[best][inside]
