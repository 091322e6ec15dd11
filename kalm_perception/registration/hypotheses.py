"""Hypotheses for one cluster: the vectorised yaw x translation grid with its local search, and 4-DoF FPFH
RANSAC. Open3D's own RANSAC estimates 6-DoF transforms and cannot take the upright constraint, so the 4-DoF
search is written here."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.spatial import cKDTree

from kalm_perception.geometry import rigid
from kalm_perception.registration.clouds import ObjectCloud, coarsened
from kalm_perception.registration.config import RegistrationConfig
from kalm_perception.registration.scoring import SceneScorer
from kalm_perception.registration.yaw import YawWindow, angle_between, yaw_of, yaw_placements, yaw_rotations
from kalm_runtime.compute import parallel_map


def grid_hypotheses(source: ObjectCloud, target: ObjectCloud, scorer: SceneScorer, config: RegistrationConfig,
                    support_known: bool, yaw_window: YawWindow | None = None) -> list[np.ndarray]:
    """Best yaw x translation grid cells over the cluster's xy footprint, scored against the image in one
    vectorised pass (yaws inside `yaw_window` only, when given). z is kept (both rest on the same fixed table)
    or, without a known table, lowest points are aligned."""
    small = coarsened(source, config.coarse.grid_voxel)
    centre = source.points.mean(axis=0)
    dz = 0.0 if support_known else target.points[:, 2].min() - source.points[:, 2].min()
    # The object's centre lies near the cluster's footprint (a cluster merged with a neighbour is larger; seen
    # from the side it lies behind the visible face, which the local search and ICP reach from the grid's edge).
    low, high = target.points[:, :2].min(axis=0), target.points[:, :2].max(axis=0)
    gx, gy = np.meshgrid(np.arange(low[0], high[0] + config.coarse.grid_step, config.coarse.grid_step),
                         np.arange(low[1], high[1] + config.coarse.grid_step, config.coarse.grid_step), indexing="ij")
    centres = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, centre[2] + dz)], axis=1)
    yaws = np.linspace(0.0, 2 * np.pi, config.coarse.yaw_steps, endpoint=False)
    if yaw_window is not None:
        yaws = yaws[yaw_window.allows(yaws)]
        if len(yaws) == 0:
            return []
    transforms = yaw_placements(yaws, centres, centre)
    chunks = np.array_split(transforms, max(1, len(transforms) // 400))
    scores = np.concatenate(parallel_map(lambda chunk: scorer.many(small.points, small.colors, chunk,
                                                                   config.coarse.grid_margin), chunks))
    coarse = diverse(transforms, scores, centre, config.coarse.grid_keep)
    return parallel_map(lambda T: local_search(small, T, centre, scorer, config), coarse)


def local_search(small: ObjectCloud, T: np.ndarray, pivot: np.ndarray, scorer: SceneScorer,
                 config: RegistrationConfig) -> np.ndarray:
    """Best yaw/shift around T within +-1 coarse yaw step and +-1 coarse grid step, at the fine depth margin:
    a 5 x 5 x 5 grid, then a 3 x 3 x 3 grid at a quarter of its spacing around the best cell."""
    yaw_span, shift_span = 2 * np.pi / config.coarse.yaw_steps, config.coarse.grid_step
    best = T
    for _ in range(2):
        yaws = np.linspace(-yaw_span, yaw_span, 5 if best is T else 3)
        shifts = np.linspace(-shift_span, shift_span, 5 if best is T else 3)
        gx, gy = np.meshgrid(shifts, shifts, indexing="ij")
        centre = best[:3, :3] @ pivot + best[:3, 3]
        centres = centre + np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
        candidates = yaw_placements(yaws, centres, pivot, base=best[:3, :3])
        scores = scorer.many(small.points, small.colors, candidates, config.scoring.free_space_margin)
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
    i = rng.integers(0, len(a), config.ransac.ransac_samples)
    j = rng.integers(0, len(a), config.ransac.ransac_samples)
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
    inliers = (np.linalg.norm(moved - b[None], axis=2) < 1.5 * config.ransac.inlier_distance).sum(axis=1)
    order = np.argsort(-inliers)[: config.ransac.ransac_keep]
    return [rigid(R[k], t[k]) for k in order]


def scaled_grid(source: ObjectCloud, config: RegistrationConfig) -> RegistrationConfig:
    """`config` with the coarse search's grid step and voxel made finer for a reference under about 0.3 m across
    (at most its diagonal over `grid_step_diagonals` and `grid_voxel_diagonals`); the same config for larger ones."""
    coarse = config.coarse
    return replace(config, coarse=replace(coarse, grid_step=min(coarse.grid_step,
                                                                source.diagonal / coarse.grid_step_diagonals),
                                          grid_voxel=coarse_voxel(source, coarse.grid_voxel, config)))


def coarse_voxel(source: ObjectCloud, voxel: float, config: RegistrationConfig) -> float:
    """`voxel`, or the reference's diagonal over `grid_voxel_diagonals` where that is finer (a small object keeps
    enough points)."""
    return min(voxel, source.diagonal / config.coarse.grid_voxel_diagonals)
