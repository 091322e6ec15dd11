"""phi(k, I): per-pixel correspondence as in the paper, batched over keypoints, with the local group check.

Similarity of a query to every valid-depth pixel of I is `w_2d * s_2d + w_fpfh * s_fpfh`, each term rescaled to
[0, 1] over the candidate pixels (as the reference code does); pixels outside I's proposal region are multiplied
by `region_discount`. The group check matches N' neighbours of the keypoint (within r of it in the reference)
and keeps the seed's match only if a majority of the neighbour matches land within `group_tolerance` of it.
This matcher is exact for small view changes; `registration` handles wide baselines.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kalm_perception.features import ImageFeatures
from kalm_perception.geometry import RGBDFrame


@dataclass(frozen=True)
class PhiConfig:
    weight_2d: float = 0.75
    weight_fpfh: float = 0.25
    region_discount: float = 0.9
    neighbours: int = 8            # N'
    neighbour_radius: float = 0.02  # r (m)
    group_tolerance: float = 0.03   # a neighbour agrees when its match is within this of the seed match (m)
    group_majority: float = 0.5     # fraction of neighbours that must agree (strictly more than)
    pixel_stride: int = 2           # candidate pixels are taken on this grid


@dataclass
class KeypointQuery:
    """Features of one keypoint and of its N' group neighbours, taken from the reference view."""

    position: np.ndarray            # (3,) world position in the reference
    descriptor: np.ndarray          # (C,)
    fpfh: np.ndarray                # (33,)
    neighbour_descriptors: np.ndarray  # (N', C)
    neighbour_fpfh: np.ndarray         # (N', 33)


@dataclass
class Match:
    """Result of phi for one keypoint: a position, or None with the reason."""

    position: np.ndarray | None
    pixel: tuple[int, int] | None
    score: float
    reason: str = ""
    occluded: bool = False  # not found because a nearer surface hides it (verification does not count the demo)

    @property
    def found(self) -> bool:
        return self.position is not None


@dataclass
class Candidates:
    """Valid-depth candidate pixels of one image with their features."""

    pixels: np.ndarray       # (M, 2) int (u, v)
    points: np.ndarray       # (M, 3) world
    descriptors: np.ndarray  # (M, C)
    fpfh: np.ndarray         # (M, 33)
    in_region: np.ndarray    # (M,) bool


def candidate_pixels(frame: RGBDFrame, features: ImageFeatures, region: np.ndarray | None,
                     stride: int) -> Candidates:
    valid = frame.valid & (features.geometry.pixel_voxel >= 0)
    grid = np.zeros_like(valid)
    grid[::stride, ::stride] = True
    v, u = np.nonzero(valid & grid)
    if len(u) == 0:
        raise ValueError(f"{frame.name}: no pixel with valid depth to match against")
    pixels = np.stack([u, v], axis=1)
    points = frame.points_world()[v, u]
    descriptors = features.descriptors.sample(pixels.astype(np.float32))
    fpfh = features.geometry.fpfh[features.geometry.pixel_voxel[v, u]]
    in_region = np.ones(len(u), dtype=bool) if region is None else np.asarray(region, dtype=bool)[v, u]
    return Candidates(pixels, points, descriptors, fpfh, in_region)


def _rescaled(similarity: np.ndarray) -> np.ndarray:
    low = similarity.min(axis=1, keepdims=True)
    high = similarity.max(axis=1, keepdims=True)
    return (similarity - low) / np.maximum(high - low, 1e-9)


def similarity(descriptors: np.ndarray, fpfh: np.ndarray, candidates: Candidates, config: PhiConfig) -> np.ndarray:
    """(Q, M) combined similarity of Q queries to the candidate pixels."""
    s_2d = _rescaled(descriptors @ candidates.descriptors.T)
    s_fpfh = _rescaled(fpfh @ candidates.fpfh.T)
    combined = config.weight_2d * s_2d + config.weight_fpfh * s_fpfh
    return np.where(candidates.in_region[None, :], combined, combined * config.region_discount)


def phi(queries: list[KeypointQuery], frame: RGBDFrame, features: ImageFeatures,
        region: np.ndarray | None = None, config: PhiConfig | None = None) -> list[Match]:
    """Match every keypoint (and its group) in one image; one Match per query, in order."""
    config = config or PhiConfig()
    if not queries:
        return []
    candidates = candidate_pixels(frame, features, region, config.pixel_stride)
    seeds_desc = np.stack([q.descriptor for q in queries])
    seeds_fpfh = np.stack([q.fpfh for q in queries])
    counts = [len(q.neighbour_descriptors) for q in queries]
    all_desc = np.concatenate([seeds_desc] + [q.neighbour_descriptors for q in queries if len(q.neighbour_descriptors)])
    all_fpfh = np.concatenate([seeds_fpfh] + [q.neighbour_fpfh for q in queries if len(q.neighbour_fpfh)])
    scores = similarity(all_desc, all_fpfh, candidates, config)
    best = scores.argmax(axis=1)
    best_score = scores[np.arange(len(best)), best]
    matches = []
    offset = len(queries)
    for index, count in enumerate(counts):
        seed = best[index]
        neighbour_best = best[offset:offset + count]
        offset += count
        matches.append(_group_checked(candidates, seed, float(best_score[index]), neighbour_best, config))
    return matches


def _group_checked(candidates: Candidates, seed: int, score: float, neighbour_best: np.ndarray,
                   config: PhiConfig) -> Match:
    position = candidates.points[seed]
    pixel = (int(candidates.pixels[seed, 0]), int(candidates.pixels[seed, 1]))
    if len(neighbour_best) == 0:
        return Match(position.copy(), pixel, score)
    distances = np.linalg.norm(candidates.points[neighbour_best] - position, axis=1)
    agreeing = float(np.mean(distances <= config.group_tolerance))
    if agreeing <= config.group_majority:
        return Match(None, None, 0.0, f"local group disagrees: {agreeing:.0%} of {len(neighbour_best)} "
                                      f"neighbour matches within {config.group_tolerance * 100:.0f} cm "
                                      f"(need > {config.group_majority:.0%})")
    return Match(position.copy(), pixel, score * agreeing)


def neighbour_indices(points: np.ndarray, seed: np.ndarray, radius: float, count: int,
                      rng: np.random.Generator) -> np.ndarray:
    """Up to `count` random indices of `points` within `radius` of `seed` (excluding the seed itself)."""
    distances = np.linalg.norm(points - seed, axis=1)
    inside = np.nonzero((distances <= radius) & (distances > 1e-6))[0]
    if len(inside) <= count:
        return inside
    return rng.choice(inside, size=count, replace=False)


def make_queries(frame: RGBDFrame, features: ImageFeatures, pixels: np.ndarray, config: PhiConfig | None = None,
                 seed: int = 0) -> list[KeypointQuery]:
    """Queries for keypoints at reference `pixels` ((K, 2) int (u, v), valid depth), with sampled neighbours."""
    config = config or PhiConfig()
    rng = np.random.default_rng(seed)
    points = frame.points_world()
    valid = frame.valid & (features.geometry.pixel_voxel >= 0)
    v, u = np.nonzero(valid)
    all_pixels = np.stack([u, v], axis=1)
    all_points = points[v, u]
    queries = []
    for pixel in np.asarray(pixels, dtype=int):
        u0, v0 = int(pixel[0]), int(pixel[1])
        if not valid[v0, u0]:
            raise ValueError(f"{frame.name}: keypoint pixel ({u0}, {v0}) has no valid depth")
        position = points[v0, u0]
        chosen = neighbour_indices(all_points, position, config.neighbour_radius, config.neighbours, rng)
        near_pixels = all_pixels[chosen].astype(np.float32)
        near_voxels = features.geometry.pixel_voxel[all_pixels[chosen, 1], all_pixels[chosen, 0]]
        seed_voxel = features.geometry.pixel_voxel[v0, u0]
        queries.append(KeypointQuery(
            position=position.astype(float),
            descriptor=features.descriptors.sample(np.array([[u0, v0]], dtype=np.float32))[0],
            fpfh=features.geometry.fpfh[seed_voxel],
            neighbour_descriptors=features.descriptors.sample(near_pixels) if len(chosen) else
            np.zeros((0, features.descriptors.dim), np.float32),
            neighbour_fpfh=features.geometry.fpfh[near_voxels] if len(chosen) else np.zeros((0, 33), np.float32),
        ))
    return queries
