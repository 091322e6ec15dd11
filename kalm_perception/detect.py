"""Run-time detection: find a loaded skill's keypoints in one RGBD frame (no demo, no model needed)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kalm_perception.correspondence import Match
from kalm_perception.geometry import RGBDFrame
from kalm_perception.matching import MatchConfig, RegistrationMatcher
from kalm_perception.registration import Registration, RegistrationConfig
from kalm_perception.skill import Skill, load_skill


@dataclass
class Detection:
    matches: list[Match]
    registration_score: float
    seconds: float
    timings: dict[str, float] = field(default_factory=dict)
    registration: Registration | None = None

    @property
    def num_found(self) -> int:
        return sum(m.found for m in self.matches)


class KeypointDetector:
    """Localises the skill's reference object in the frame (registration), then checks every keypoint."""

    def __init__(self, skill: Skill | str | Path, match_config: MatchConfig | None = None,
                 registration_config: RegistrationConfig | None = None) -> None:
        self.skill = skill if isinstance(skill, Skill) else load_skill(skill)
        support = self.skill.metadata.get("support_height")
        self.matcher = RegistrationMatcher(self.skill.reference, match_config, registration_config, support)

    def detect(self, frame: RGBDFrame) -> Detection:
        start = time.perf_counter()
        registration = self.matcher.register(frame)
        registered = time.perf_counter()
        matches, registration = self.matcher.match(self.skill.groups, frame, "detect", registration)
        end = time.perf_counter()
        score = 0.0 if registration is None else float(registration.score)
        return Detection(matches, score, end - start, {"register": registered - start, "check": end - registered},
                         registration)

    def positions(self, detection: Detection) -> np.ndarray:
        """(K, 3) positions, NaN for keypoints not found."""
        return np.array([m.position if m.found else np.full(3, np.nan) for m in detection.matches])
