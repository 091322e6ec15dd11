"""How far to trust a run-time registration: a confidence per keypoint and for the set, and a refusal's reason.

The registration score alone does not separate right from wrong (a look-alike or a turned box scores as high as
the truth; an occluder lowers a right one). The checks here do, each in [0, 1]:
- agreement: the best placement against its rivals (`Registration.alternatives`, scored again at full resolution)
  that put the keypoints elsewhere; a rival that scores nearly as well makes the answer a coin toss. For a
  yaw-symmetric reference a rival is judged at its turn nearest the answer: a turn of the symmetry looks the same
  and registrations are given at one canonical turn (`symmetry.canonical`), so it is no doubt;
- support, per keypoint: of the reference's points around it that face the camera, the share the camera sees at
  the depth the placement predicts (depth only, so it holds under any light), the rest being seen past;
- occlusion, per keypoint: the share of those points behind something that is not the object itself.
A keypoint's confidence is its support; the set's is the least of the agreement, the median support over the
keypoints that are not occluded, and how much of the object the view holds (a far view has few points).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from kalm_perception.geometry import RGBDFrame, in_image, invert, project, transform_points
from kalm_perception.registration.clouds import ObjectCloud
from kalm_perception.registration.config import RegistrationConfig
from kalm_perception.registration.scoring import SceneScorer, self_occluded
from kalm_perception.registration.symmetry import YawSymmetry, symmetric_poses


@dataclass(frozen=True)
class ConfidenceConfig:
    support_radius: float = 0.04    # reference points this close to a keypoint are its support (m)
    depth_margin: float = 0.015     # a point is seen when the camera sees a surface this close to it (m)
    rival_distance: float = 0.03    # a rival placement moves the keypoints at least this far (median, m)
    rival_margin: float = 0.1       # agreement 1 when the best rival scores this much lower, 0 when equal
    min_visible_points: int = 150   # the view holds at least this many of the reference's points for full trust
    occluded_share: float = 0.5     # a keypoint with more of its support occluded than this is occluded
    min_confidence: float = 0.75    # under this, the set is refused (calibrated on tuning seeds, docs/benchmarks.md)


@dataclass
class Confidence:
    """The checks of one detection."""

    keypoints: np.ndarray   # (K,) per-keypoint confidence in [0, 1]
    occluded: np.ndarray    # (K,) bool: most of the keypoint's support hidden by something else
    agreement: float
    support: float          # median keypoint support over the keypoints not occluded
    visible_points: int     # reference points the placement puts in view, facing the camera
    coverage: float         # visible_points against `min_visible_points`, at most 1
    rival_cm: float         # how far the best rival puts the keypoints (median, cm; NaN: no rival)

    @property
    def value(self) -> float:
        return float(min(self.agreement, self.support, self.coverage))

    def refusal(self, config: ConfidenceConfig) -> str:
        """'' when the set is trusted, else why not (the weakest check named first)."""
        if self.value >= config.min_confidence:
            return ""
        if self.occluded.mean() > 0.5:
            return (f"occluded: {int(self.occluded.sum())}/{len(self.occluded)} keypoints behind something "
                    f"nearer (confidence {self.value:.2f} < {config.min_confidence})")
        reasons = {"agreement": (self.agreement, f"low agreement: a placement {self.rival_cm:.0f} cm away scores "
                                                 f"nearly as well (agreement {self.agreement:.2f})"),
                   "support": (self.support, f"poor fit: the camera sees past the keypoints' surroundings "
                                             f"(support {self.support:.2f})"),
                   "coverage": (self.coverage, f"too far / too few points: {self.visible_points} of the object's "
                                               f"points in view (need {config.min_visible_points})")}
        weakest = min(reasons.values(), key=lambda item: item[0])
        return f"{weakest[1]}; confidence {self.value:.2f} < {config.min_confidence}"


class ConfidenceModel:
    """The checks for one skill: the reference cloud and its keypoints' support, found once."""

    def __init__(self, reference: ObjectCloud, keypoints: np.ndarray, registration: RegistrationConfig,
                 config: ConfidenceConfig | None = None, symmetry: YawSymmetry | None = None) -> None:
        self.reference = reference
        self.symmetry = symmetry  # the reference's yaw symmetry (`yaw_symmetry`), None: none
        self.keypoints = np.asarray(keypoints, dtype=float)
        self.registration = registration
        # rivals are scored as the run-time retry scores (colours up to per-channel gains), so that a placement
        # found under a dimmed light is not doubted for its colours alone
        limit = max(registration.scoring.colour_gain_limit, registration.scoring.relight_gain_limit)
        self.scoring = replace(registration, scoring=replace(registration.scoring, colour_gain_limit=limit))
        self.config = config or ConfidenceConfig()
        tree = cKDTree(reference.points)
        self.support_of = tree.query_ball_point(self.keypoints, self.config.support_radius)

    def __call__(self, frame: RGBDFrame, transform: np.ndarray,
                 alternatives: list[tuple[float, np.ndarray]]) -> Confidence:
        seen, occluded, facing = self.visibility(frame, transform)
        support, blocked, set_support, overall = self.support(seen, occluded, facing)
        agreement, rival_cm = self.agreement(frame, transform, alternatives)
        keypoints = np.where(np.isfinite(support), support, overall) * ~blocked
        visible = int(facing.sum())
        coverage = min(1.0, visible / max(self.config.min_visible_points, 1))
        return Confidence(np.clip(keypoints, 0.0, 1.0), blocked, agreement, set_support, visible, coverage,
                          rival_cm)

    def support(self, seen: np.ndarray, occluded: np.ndarray, facing: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, float, float]:
        """From `visibility`'s per-point judgement: (per-keypoint support, NaN where none of its surroundings is
        judged; per-keypoint occluded; the set's support, the median over the keypoints not occluded; the share
        of the object's judged points seen where the placement puts them)."""
        # where a keypoint's surroundings do not face the camera, the object as a whole stands in for them
        overall = float(seen[facing & ~occluded].mean()) if (facing & ~occluded).any() else 0.0
        overall_occluded = float(occluded[facing].mean()) if facing.any() else 0.0
        support = np.zeros(len(self.keypoints))
        blocked = np.zeros(len(self.keypoints), dtype=bool)
        for k, index in enumerate(self.support_of):
            index = np.asarray(index, dtype=int)
            judged = index[facing[index] & ~occluded[index]]
            share = occluded[index[facing[index]]].mean() if facing[index].any() else overall_occluded
            blocked[k] = share > self.config.occluded_share
            support[k] = seen[judged].mean() if len(judged) else np.nan
        open_support = support[~blocked & np.isfinite(support)]
        set_support = float(np.median(open_support)) if len(open_support) else overall
        return support, blocked, set_support, overall

    def visibility(self, frame: RGBDFrame, transform: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per reference point placed by `transform`: seen at its depth, occluded by something that is not the
        object, and facing the camera (in view and not behind the object's own nearer surface)."""
        count = len(self.reference.points)
        seen, occluded, facing = (np.zeros(count, dtype=bool) for _ in range(3))
        camera_points = transform_points(invert(frame.T_world_cam), transform_points(transform,
                                                                                     self.reference.points))
        uv = project(camera_points, frame.K)
        inside = np.flatnonzero(in_image(frame, uv) & (camera_points[:, 2] > 0))
        if len(inside) == 0:
            return seen, occluded, facing
        pixels = np.rint(uv[inside]).astype(int)
        predicted = camera_points[inside, 2]
        front = ~self_occluded(pixels, predicted, frame, self.registration)
        observed = frame.depth[pixels[:, 1], pixels[:, 0]]
        margin = self.config.depth_margin
        facing[inside] = front
        seen[inside] = front & np.isfinite(observed) & (np.abs(observed - predicted) <= margin)
        occluded[inside] = front & np.isfinite(observed) & (observed < predicted - margin)
        return seen, occluded, facing

    def agreement(self, frame: RGBDFrame, transform: np.ndarray, alternatives: list[tuple[float, np.ndarray]]
                  ) -> tuple[float, float]:
        """(agreement, how far the best rival moves the keypoints in cm): rivals are the alternatives that move
        the keypoints at least `rival_distance` (at their turn of the symmetry nearest the answer), scored with
        the best at full resolution under one colour rule (the search's scores mix its colour passes and its
        coarse and full clouds)."""
        placed = transform_points(transform, self.keypoints)

        def moved(T: np.ndarray) -> float:
            poses = [T] if self.symmetry is None else symmetric_poses(T, self.symmetry)
            return min(float(np.median(np.linalg.norm(transform_points(P, self.keypoints) - placed, axis=1)))
                       for P in poses)

        rivals = [(T, distance) for _, T in alternatives if (distance := moved(T)) >= self.config.rival_distance]
        if not rivals:
            return 1.0, float("nan")
        scorer = SceneScorer(frame, self.scoring)
        score = scorer(self.reference, transform)[0]
        scores = [scorer(self.reference, T)[0] for T, _ in rivals]
        best = int(np.argmax(scores))
        agreement = float(np.clip((score - scores[best]) / self.config.rival_margin, 0.0, 1.0))
        return agreement, rivals[best][1] * 100
