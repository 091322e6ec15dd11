"""Wide-baseline phi: locate keypoints through an object-level registration, then check each one locally.

phi(k, I) registers the skill's reference object cloud into I (`registration.search.register`, computed once per image
for all keypoints), transfers k and its N' group neighbours (within r of k on the reference), and checks them
against I's depth and colour: a point is *confirmed* (I sees a surface of the right colour at its predicted
depth), *occluded* (something nearer hides it), *seen past* (I sees farther: the transfer is wrong there) or
*outside* the image. The group check asks a majority of the group to agree:
- mode "verify" (distillation): a majority confirmed, so the keypoint is visibly found in that demo; a majority
  occluded (a nearer surface, often the object's own front, hides it) marks the demo as one that cannot tell;
- mode "detect" (run time): no majority seen past, so occluded keypoints keep their predicted position.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from kalm_perception.correspondence import Match
from kalm_perception.geometry import RGBDFrame, in_image, invert, project, transform_points
from kalm_perception.registration.clouds import ObjectCloud, SceneCrop, scene_crop
from kalm_perception.registration.config import RegistrationConfig
from kalm_perception.registration.hypotheses import scaled_grid
from kalm_perception.registration.scoring import colours_agree
from kalm_perception.registration.search import Registration, SearchConstraints, register, retried
from kalm_perception.registration.symmetry import yaw_symmetry

CONFIRMED, OCCLUDED, SEEN_PAST, OUTSIDE = "confirmed", "occluded", "seen past", "outside the image"


@dataclass(frozen=True)
class MatchConfig:
    neighbours: int = 8             # N'
    neighbour_radius: float = 0.02  # r (m)
    depth_tolerance: float = 0.015  # |observed - predicted depth| for "confirmed" (m)
    colour_tolerance: float = 0.3
    hue_tolerance_deg: float = 12.0  # or this close in hue (registration.scoring.colours_agree)
    confirm_window: int = 1         # pixels around the predicted one that may confirm it
    group_majority: float = 0.5     # strictly more than this fraction must agree
    min_registration_score: float = 0.2


@dataclass
class KeypointGroups:
    """Keypoints on the reference with their N' neighbours (reference world frame)."""

    positions: np.ndarray    # (K, 3)
    colors: np.ndarray       # (K, 3) in [0, 1]
    neighbours: np.ndarray   # (K, N', 3), NaN-padded where fewer neighbours exist
    neighbour_colors: np.ndarray  # (K, N', 3)


def make_groups(positions: np.ndarray, reference: ObjectCloud, config: MatchConfig,
                rng: np.random.Generator) -> KeypointGroups:
    """Sample N' neighbours of each keypoint within r among the reference points."""
    from scipy.spatial import cKDTree

    from kalm_perception.correspondence import neighbour_indices

    positions = np.atleast_2d(np.asarray(positions, dtype=float))
    tree = cKDTree(reference.points)
    _, nearest = tree.query(positions)
    neighbours = np.full((len(positions), config.neighbours, 3), np.nan)
    neighbour_colors = np.full((len(positions), config.neighbours, 3), np.nan)
    for k, position in enumerate(positions):
        chosen = neighbour_indices(reference.points, position, config.neighbour_radius, config.neighbours, rng)
        neighbours[k, : len(chosen)] = reference.points[chosen]
        neighbour_colors[k, : len(chosen)] = reference.colors[chosen]
    return KeypointGroups(positions, reference.colors[nearest], neighbours, neighbour_colors)


def classify(frame: RGBDFrame, points: np.ndarray, colors: np.ndarray, config: MatchConfig) -> np.ndarray:
    """Visibility class of each (N, 3) world point in `frame` (see module doc)."""
    camera_points = transform_points(invert(frame.T_world_cam), points)
    uv = project(camera_points, frame.K)
    labels = np.full(len(points), OUTSIDE, dtype=object)
    inside = in_image(frame, uv) & (camera_points[:, 2] > 0) & np.isfinite(points).all(axis=1)
    if not inside.any():
        return labels
    pixels = np.rint(uv[inside]).astype(int)
    predicted = camera_points[inside, 2]
    height, width = frame.shape
    # A point counts as seen where any pixel of a small window agrees: the registration is good to about a
    # pixel or two, and a thin part (a handle) is only a few pixels wide.
    r = config.confirm_window
    offsets = [(du, dv) for dv in range(-r, r + 1) for du in range(-r, r + 1)]
    confirmed = np.zeros(len(pixels), dtype=bool)
    all_past = np.ones(len(pixels), dtype=bool)
    for du, dv in offsets:
        u = np.clip(pixels[:, 0] + du, 0, width - 1)
        v = np.clip(pixels[:, 1] + dv, 0, height - 1)
        seen = frame.depth[v, u]
        colour = colours_agree(frame.rgb[v, u].astype(float) / 255.0, colors[inside], config.colour_tolerance,
                               config.hue_tolerance_deg)
        confirmed |= np.isfinite(seen) & (np.abs(seen - predicted) <= config.depth_tolerance) & colour
        all_past &= ~np.isfinite(seen) | (seen > predicted + config.depth_tolerance)
    result = np.full(int(inside.sum()), OCCLUDED, dtype=object)
    result[all_past] = SEEN_PAST
    result[confirmed] = CONFIRMED
    labels[inside] = result
    return labels


class RegistrationMatcher:
    def __init__(self, reference: ObjectCloud, match_config: MatchConfig | None = None,
                 registration_config: RegistrationConfig | None = None, support_height: float | None = None) -> None:
        self.reference = reference
        self.support_height = support_height
        self.config = match_config or MatchConfig()
        self.registration_config = registration_config or RegistrationConfig()
        self.symmetry = yaw_symmetry(reference)
        fine = scaled_grid(reference, self.registration_config)
        self.fine_grid = None if fine == self.registration_config else fine  # small objects only

    def search(self, frame: RGBDFrame, admissible: Callable[[np.ndarray], bool] | None = None,
               near: tuple[np.ndarray, float] | None = None, region: np.ndarray | None = None
               ) -> Registration | None:
        """The run-time search (no contact cue): `register` within the yaw and position windows; for a small
        object that registers under accept_score, the better of that and a search on a finer grid (`scaled_grid`),
        since a small object's turns can outscore its truth on the plain grid. Demos register on the plain grid:
        distilling on the finer one lost views. Only the part of the view the position window lets the object
        reach is searched (`scene_crop`)."""
        crop = scene_crop(near, self.reference, self.registration_config, self.support_height)
        registration = self.register(frame, region=region, admissible=admissible, near=near, crop=crop)
        if self.fine_grid is None:
            return registration
        return retried(registration, lambda: self.register(frame, region=region, admissible=admissible, near=near,
                                                           config=self.fine_grid, crop=crop),
                       self.fine_grid.acceptance.accept_score)

    def register(self, frame: RGBDFrame, extra: list[np.ndarray] | None = None, search: bool = True,
                 admissible: Callable[[np.ndarray], bool] | None = None, region: np.ndarray | None = None,
                 near: tuple[np.ndarray, float] | None = None, config: RegistrationConfig | None = None,
                 crop: SceneCrop | None = None) -> Registration | None:
        """`register` of the reference in `frame`, with the matcher's config unless `config` is given."""
        constraints = SearchConstraints(extra=extra, search=search, support_height=self.support_height,
                                        admissible=admissible, region=region, symmetry=self.symmetry, near=near)
        return register(self.reference, frame, config or self.registration_config, constraints, crop=crop)

    def match(self, groups: KeypointGroups, frame: RGBDFrame, mode: str, registration: Registration | None,
              min_score: float | None = None) -> list[Match]:
        """phi for every keypoint in one frame under `registration` (`register`'s answer for this frame; None:
        the object was not found); `min_score` overrides the registration threshold (e.g. for a registration a
        contact cue confirmed)."""
        if mode not in ("detect", "verify"):
            raise ValueError(f"mode must be 'detect' or 'verify', got '{mode}'")
        count = len(groups.positions)
        threshold = self.config.min_registration_score if min_score is None else min_score
        if registration is None or registration.score < threshold:
            score = "none" if registration is None else f"{registration.score:.2f}"
            reason = f"object not found in {frame.name}: best registration score {score} < {threshold}"
            return [Match(None, None, 0.0, reason) for _ in range(count)]
        T = registration.transform
        seeds = transform_points(T, groups.positions)
        neighbours = transform_points(T, groups.neighbours.reshape(-1, 3)).reshape(groups.neighbours.shape)
        seed_labels = classify(frame, seeds, groups.colors, self.config)
        flat_labels = classify(frame, neighbours.reshape(-1, 3), groups.neighbour_colors.reshape(-1, 3), self.config)
        neighbour_labels = flat_labels.reshape(neighbours.shape[:2])
        has = np.isfinite(groups.neighbours[..., 0])
        uv = project(transform_points(invert(frame.T_world_cam), seeds), frame.K)
        matches = []
        for k in range(count):
            group = np.concatenate([[seed_labels[k]], neighbour_labels[k][has[k]]])
            matches.append(self._decide(group, seeds[k], uv[k], registration.score, mode))
        return matches

    def _decide(self, group: np.ndarray, position: np.ndarray, uv: np.ndarray, score: float, mode: str) -> Match:
        confirmed = float(np.mean(group == CONFIRMED))
        seen_past = float(np.mean(group == SEEN_PAST))
        outside = float(np.mean(group == OUTSIDE))
        pixel = None if not np.isfinite(uv).all() else (int(round(uv[0])), int(round(uv[1])))
        majority = self.config.group_majority
        if outside > majority:
            return Match(None, None, 0.0, f"outside the image ({outside:.0%} of its group)")
        if seen_past > majority:
            return Match(None, None, 0.0, f"the camera sees past {seen_past:.0%} of its group "
                                          "(registration does not hold here)")
        occluded = float(np.mean(group == OCCLUDED))
        if mode == "verify" and occluded > majority:
            return Match(None, None, 0.0, f"occluded: {occluded:.0%} of its group behind a nearer surface",
                         occluded=True)
        if mode == "verify" and confirmed <= majority:
            return Match(None, None, 0.0, f"not visibly confirmed: {confirmed:.0%} of its group at the "
                                          f"predicted depth and colour (need > {majority:.0%})")
        return Match(position.copy(), pixel, float(score * max(confirmed, 1e-3) ** 0.5))
