"""Scene segmentation: the support plane (table) and the object clusters above it that may hold the reference."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from scipy.spatial import cKDTree

from kalm_perception.geometry import RGBDFrame, pixel_index, to_cloud, world_to_pixels
from kalm_perception.registration.clouds import ObjectCloud
from kalm_perception.registration.config import RegistrationConfig

UP = np.array([0.0, 0.0, 1.0])


def ransac_plane(points: np.ndarray, threshold: float, iterations: int, rng: np.random.Generator) -> np.ndarray:
    """Plane (a, b, c, d), unit normal, with the most points within `threshold`, refitted to them by least squares.
    Hand-written instead of Open3D's `segment_plane`: that one draws from a global generator across threads, so
    the same frame, seeded, gives different planes from run to run and a distillation is not repeatable."""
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
        return points[:, 2] > support_height + config.support.plane_distance, support_height
    search = np.ones(len(points), dtype=bool)
    cos_tol = np.cos(np.radians(config.support.up_tolerance_deg))
    planes: list[tuple[int, float, np.ndarray]] = []
    rng = np.random.default_rng(0)
    for _ in range(config.support.max_planes + 4):
        remaining = np.nonzero(search)[0]
        if len(remaining) < config.support.plane_min_points:
            break
        # RANSAC on a subsample (the plane is large), inliers counted on every remaining point.
        sample = remaining if len(remaining) <= 6000 else rng.choice(remaining, 6000, replace=False)
        model = ransac_plane(points[sample], config.support.plane_distance, 150, rng)
        normal = model[:3]
        distance = np.abs(points[remaining] @ normal + model[3])
        inliers = remaining[distance <= config.support.plane_distance]
        if len(inliers) < config.support.plane_min_points:
            break
        search[inliers] = False
        if abs(normal @ UP) >= cos_tol:
            planes.append((len(inliers), float(np.median(points[inliers, 2])), inliers))
            if len(planes) >= config.support.max_planes:
                break
    if not planes:
        return np.ones(len(points), dtype=bool), None
    largest = max(count for count, _, _ in planes)
    top = max(height for count, height, _ in planes if count >= 0.3 * largest)
    return points[:, 2] > top + config.support.plane_distance, top


def clusters(points: np.ndarray, config: RegistrationConfig) -> list[np.ndarray]:
    """DBSCAN clusters (Open3D), largest first, as index arrays."""
    if len(points) == 0:
        return []
    labels = np.asarray(to_cloud(points).cluster_dbscan(eps=config.clusters.cluster_eps,
                                                        min_points=6, print_progress=False))
    groups = [np.nonzero(labels == label)[0] for label in range(labels.max() + 1)]
    groups = [g for g in groups if len(g) >= config.clusters.min_cluster_points]
    return sorted(groups, key=len, reverse=True)


def plausible_clusters(points: np.ndarray, colors: np.ndarray, keep: np.ndarray, source: ObjectCloud,
                       config: RegistrationConfig, near: tuple[np.ndarray, float] | None = None
                       ) -> Iterator[np.ndarray]:
    """Clusters above the support, of points coloured like the reference, whose size fits the reference (and
    with a point within near's radius of its point, in x and y, when given), largest first.

    Colour first: it separates the object from a wall or tray it touches, which geometry alone merges, and the
    button's pure red from the arm's paler red (a hue rule would merge them). Then the clusters of all points
    above the support (up to `max_clusters` more; those mostly made of an earlier cluster are skipped): the
    object's own colour may not match the reference's (a red cap lit pink from above, a button seen in shade while
    the arm's red links match). A generator: `register` stops at the first cluster registered well, so the second,
    costlier clustering runs only where the coloured clusters failed.
    """
    kept = np.nonzero(keep)[0]
    distance, _ = cKDTree(shading_invariant(source.colors)).query(shading_invariant(colors[kept]),
                                                                  distance_upper_bound=config.clusters.chroma_tolerance)
    coloured = kept[np.isfinite(distance)]
    pools = [coloured, kept] if len(coloured) >= 0.3 * len(source.points) else [kept]
    chosen: list[np.ndarray] = []
    for pool in pools:
        listed = np.concatenate(chosen) if chosen else np.zeros(0, dtype=int)
        fitting = [pool[group] for group in clusters(points[pool], config)
                   if _fits(points[pool[group]], source, config, near)
                   and np.isin(pool[group], listed).mean() <= 0.5]
        for cluster in fitting[: config.clusters.max_clusters]:
            chosen.append(cluster)
            yield cluster


def _fits(cluster: np.ndarray, source: ObjectCloud, config: RegistrationConfig,
          near: tuple[np.ndarray, float] | None) -> bool:
    extent = float(np.linalg.norm(cluster.max(axis=0) - cluster.min(axis=0)))
    if not config.clusters.size_range[0] <= extent / max(source.diagonal, 1e-6) <= config.clusters.size_range[1]:
        return False
    return near is None or float(np.linalg.norm(cluster[:, :2] - near[0][:2], axis=1).min()) <= near[1]


def shading_invariant(colors: np.ndarray) -> np.ndarray:
    """Chromaticity (r, g, b over their sum) plus a weak log-brightness term: a face keeps its value whether it
    is lit or in shade, while grey, wood and green stay apart."""
    total = colors.sum(axis=1, keepdims=True)
    chroma = colors / np.maximum(total, 1e-3)
    return np.concatenate([chroma, 0.05 * np.log(np.maximum(total, 0.03))], axis=1)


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
