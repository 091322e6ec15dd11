"""Run-time detection: find a loaded skill's keypoints in one RGBD frame (no demo, no model needed).

With a VLM (`locator`, an OpenAIProposer) the new view is first shown to the model with the skill's task, as the
paper does; its cells are tried first by the registration. Without one, every plausible cluster is searched.
Every detection carries a confidence per keypoint (each Match's `score`) and for the set
(`registration.confidence`); a set under `min_confidence` is refused: every keypoint "not found" with the reason
(occluded, low agreement, poor fit, too far), rather than a confident wrong answer. A frame that does not
register at `accept_score` is registered again with colours matched up to per-channel gains (a dimmed or tinted
light; ScoringConfig's `relight_gain_limit`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from kalm_perception.correspondence import Match
from kalm_perception.geometry import RGBDFrame, rigid_fit, transform_points, world_to_pixels
from kalm_perception.matching import MatchConfig, RegistrationMatcher
from kalm_perception.proposal import CellProposal, OpenAIProposer
from kalm_perception.registration.confidence import Confidence, ConfidenceConfig, ConfidenceModel
from kalm_perception.registration.config import RegistrationConfig
from kalm_perception.registration.search import Registration, retried
from kalm_perception.registration.yaw import position_window, yaw_window
from kalm_perception.skill import Skill, load_skill


@dataclass
class Detection:
    matches: list[Match]
    registration_score: float
    seconds: float
    timings: dict[str, float] = field(default_factory=dict)
    registration: Registration | None = None
    located: CellProposal | None = None  # the VLM's answer for this view, when a locator is configured
    confidence: Confidence | None = None  # None when the object was not found at all
    refusal: str = ""  # why the set was refused ('' when answered)
    unrefused: list[Match] = field(default_factory=list)  # the matches before the refusal (benchmarks compare)

    @property
    def num_found(self) -> int:
        return sum(m.found for m in self.matches)


IN_PLACE, MOVED, UNKNOWN = "in place", "moved", "unknown"


@dataclass(frozen=True)
class PlacementConfig:
    """When `KeypointDetector.verify` calls an object moved or in place (calibrated by benchmarks.verify_placement)."""

    moved_support: float = 0.3      # at most this share of the visible surface seen where it was: moved
    in_place_support: float = 0.6   # at least this share: in place (between the two: unknown)
    min_visible_points: int = 60    # fewer reference points in view and not hidden: unknown


@dataclass(frozen=True)
class Placement:
    """Whether the object still stands where a detection put it: `verdict` IN_PLACE, MOVED or UNKNOWN."""

    verdict: str
    support: float   # share of the object's visible surface the camera sees where the detection put it
    visible: int     # reference points in view, facing the camera and not hidden behind something nearer
    reason: str
    seconds: float = 0.0


class KeypointDetector:
    """Localises the skill's reference object in the frame (registration), then checks every keypoint."""

    def __init__(self, skill: Skill | str | Path, match_config: MatchConfig | None = None,
                 registration_config: RegistrationConfig | None = None,
                 locator: OpenAIProposer | None = None, confidence_config: ConfidenceConfig | None = None) -> None:
        self.skill = skill if isinstance(skill, Skill) else load_skill(skill)
        support = self.skill.metadata.get("support_height")
        self.matcher = RegistrationMatcher(self.skill.reference, match_config, registration_config, support)
        self.locator = locator
        self.relit = self.relit_matcher(match_config, support)
        self.confidence = ConfidenceModel(self.skill.reference, self.skill.groups.positions,
                                          self.matcher.registration_config, confidence_config,
                                          self.matcher.symmetry)
        # The yaws the object had across the demos (skills from before they were recorded: any yaw).
        self.admissible = yaw_window(self.skill.metadata.get("demo_yaws_deg", []),
                                     self.matcher.registration_config.windows.yaw_margin_deg)
        # Where the object stood across the demos (older skills: anywhere).
        self.near = position_window(self.skill.metadata.get("demo_positions", []),
                                    self.matcher.registration_config.windows.position_margin)

    def detect(self, frame: RGBDFrame) -> Detection:
        """Raises ProposalError when a configured VLM gives no valid answer (the message names every attempt)."""
        start = time.perf_counter()
        located = self.locator.locate(frame, self.skill.task) if self.locator is not None else None
        region = self.locator.grid.region(frame.shape, located.cells) if located is not None else None
        asked = time.perf_counter()
        registration = self.register_lit(frame, region)
        registered = time.perf_counter()
        matches = self.matcher.match(self.skill.groups, frame, "detect", registration)
        checked = time.perf_counter()
        confidence = None if not any(m.found for m in matches) else self.confidence(
            frame, registration.transform, self.rivals(frame, registration, region))
        answered, refusal = self.trusted(matches, confidence)
        end = time.perf_counter()
        score = 0.0 if registration is None else float(registration.score)
        timings = {"register": registered - asked, "check": checked - registered, "confidence": end - checked}
        if located is not None:
            timings["locate"] = asked - start
        return Detection(answered, score, end - start, timings, registration, located, confidence, refusal, matches)

    def verify(self, frame: RGBDFrame, positions: np.ndarray, found: np.ndarray,
               config: PlacementConfig | None = None) -> Placement:
        """Whether the object is still where `positions` ((K, 3), this skill's keypoints as a detection found them;
        `found` (K,) bool) put it: a check of depth alone (no search, a few ms), for watching the object while the
        arm moves. The object's pose is fitted to the found keypoints; its reference points are then placed and
        each judged as the confidence does (`ConfidenceModel.visibility`): seen at its depth, seen past (nothing
        there any more), or hidden behind something nearer (the arm: not judged). Raises ValueError when fewer
        than 3 keypoints are found or their count is not the skill's."""
        config = config or PlacementConfig()
        start = time.perf_counter()
        positions, found = np.asarray(positions, dtype=float), np.asarray(found, dtype=bool)
        if positions.shape != (self.skill.num_keypoints, 3) or found.shape != (self.skill.num_keypoints,):
            raise ValueError(f"skill '{self.skill.name}' has {self.skill.num_keypoints} keypoints; got positions "
                             f"{positions.shape} and found {found.shape}")
        if found.sum() < 3:
            raise ValueError(f"{int(found.sum())} keypoints found: the object's pose needs at least 3")
        T = rigid_fit(self.skill.groups.positions[found], positions[found])
        seen, occluded, facing = self.confidence.visibility(frame, T)
        visible = int((facing & ~occluded).sum())
        _, _, around_keypoints, whole = self.confidence.support(seen, occluded, facing)
        support = min(whole, around_keypoints)  # the keypoints' surroundings as well as the object as a whole
        if visible < config.min_visible_points:
            verdict, reason = UNKNOWN, (f"only {visible} of the object's points in view and not hidden (need "
                                        f"{config.min_visible_points}; {int((facing & occluded).sum())} hidden)")
        elif support <= config.moved_support:
            verdict, reason = MOVED, f"{support:.0%} of its visible surface is where it was"
        elif support >= config.in_place_support:
            verdict, reason = IN_PLACE, f"{support:.0%} of its visible surface is where it was"
        else:
            verdict, reason = UNKNOWN, f"{support:.0%} of its visible surface is where it was: neither"
        return Placement(verdict, support, visible, reason, time.perf_counter() - start)

    def rivals(self, frame: RGBDFrame, registration: Registration, region: np.ndarray | None
               ) -> list[tuple[float, np.ndarray]]:
        """The registration's alternatives that could be the object: with a VLM's region, those whose reference
        centre lies inside it (a look-alike the VLM did not name is no doubt about the one it named)."""
        if region is None:
            return registration.alternatives
        centre = self.skill.reference.points.mean(axis=0)
        kept = []
        for score, T in registration.alternatives:
            u, v = np.rint(world_to_pixels(frame, transform_points(T, centre[None]))[0]).astype(int)
            if 0 <= v < region.shape[0] and 0 <= u < region.shape[1] and region[v, u]:
                kept.append((score, T))
        return kept

    def trusted(self, matches: list[Match], confidence: Confidence | None) -> tuple[list[Match], str]:
        """The matches with their keypoint confidence as score, or all "not found" with the refusal's reason."""
        if confidence is None:
            return matches, ""
        refusal = confidence.refusal(self.confidence.config)
        if refusal:
            return [Match(None, None, 0.0, f"refused: {refusal}") for _ in matches], refusal
        return [replace(m, score=float(c)) if m.found else m
                for m, c in zip(matches, confidence.keypoints, strict=True)], ""

    def relit_matcher(self, match_config: MatchConfig | None, support: float | None) -> RegistrationMatcher | None:
        """The matcher that matches colours up to per-channel gains (None where `relight_gain_limit` is 0)."""
        config = self.matcher.registration_config
        limit = config.scoring.relight_gain_limit
        if limit <= 0:
            return None
        gained = replace(config, scoring=replace(config.scoring, colour_gain_limit=limit))
        return RegistrationMatcher(self.skill.reference, match_config, gained, support)

    def register_lit(self, frame: RGBDFrame, region: np.ndarray | None) -> Registration | None:
        """`register`; where that is under accept_score, the better of it and the search with colours matched up
        to per-channel gains (`relit`)."""
        registration = self.register(frame, region)
        if self.relit is None:
            return registration
        return retried(registration, lambda: self.relit.search(frame, self.admissible, self.near, region),
                       self.matcher.registration_config.acceptance.accept_score)

    def register(self, frame: RGBDFrame, region: np.ndarray | None) -> Registration | None:
        """The skill's registration in `frame` (`RegistrationMatcher.search` within the demos' windows)."""
        return self.matcher.search(frame, self.admissible, self.near, region)

    def positions(self, detection: Detection) -> np.ndarray:
        """(K, 3) positions, NaN for keypoints not found."""
        return np.array([m.position if m.found else np.full(3, np.nan) for m in detection.matches])
