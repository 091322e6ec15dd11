"""Run-time detection: find a loaded skill's keypoints in one RGBD frame (no demo, no model needed).

With a VLM (`locator`, an OpenAIProposer) the new view is first shown to the model with the skill's task, as the
paper does; its cells are tried first by the registration. Without one, every plausible cluster is searched.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kalm_perception.correspondence import Match
from kalm_perception.geometry import RGBDFrame
from kalm_perception.matching import MatchConfig, RegistrationMatcher
from kalm_perception.proposal import CellProposal, OpenAIProposer
from kalm_perception.registration.config import RegistrationConfig
from kalm_perception.registration.search import Registration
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

    @property
    def num_found(self) -> int:
        return sum(m.found for m in self.matches)


class KeypointDetector:
    """Localises the skill's reference object in the frame (registration), then checks every keypoint."""

    def __init__(self, skill: Skill | str | Path, match_config: MatchConfig | None = None,
                 registration_config: RegistrationConfig | None = None,
                 locator: OpenAIProposer | None = None) -> None:
        self.skill = skill if isinstance(skill, Skill) else load_skill(skill)
        support = self.skill.metadata.get("support_height")
        self.matcher = RegistrationMatcher(self.skill.reference, match_config, registration_config, support)
        self.locator = locator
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
        registration = self.register(frame, region)
        registered = time.perf_counter()
        matches = self.matcher.match(self.skill.groups, frame, "detect", registration)
        end = time.perf_counter()
        score = 0.0 if registration is None else float(registration.score)
        timings = {"register": registered - asked, "check": end - registered}
        if located is not None:
            timings["locate"] = asked - start
        return Detection(matches, score, end - start, timings, registration, located)

    def register(self, frame: RGBDFrame, region: np.ndarray | None) -> Registration | None:
        """The skill's registration in `frame` (`RegistrationMatcher.search` within the demos' windows)."""
        return self.matcher.search(frame, self.admissible, self.near, region)

    def positions(self, detection: Detection) -> np.ndarray:
        """(K, 3) positions, NaN for keypoints not found."""
        return np.array([m.position if m.found else np.full(3, np.nan) for m in detection.matches])
