"""One skill trial as a sequence of stages over abstract backends (no rclpy: the node supplies ROS clients).

Every stage has a time limit and fails with a reason naming the stage and the service behind it. Motion happens
only in the last two stages, after keypoints, candidates and a feasible plan exist; a cancel between or during
stages stops the trial (and the bridge stops the arm).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol

import numpy as np

from kalm_msgs_py.kalm_types import KeypointSet, TrajectoryCandidate
from kalm_msgs_py.trajectory import JointTrajectoryData


class Stage(StrEnum):
    DETECT = "detect"
    SAMPLE = "sample"
    FEASIBILITY = "feasibility"
    APPROACH = "approach"
    EXECUTE = "execute"
    DONE = "done"


TIMED_STAGES = (Stage.DETECT, Stage.SAMPLE, Stage.FEASIBILITY, Stage.APPROACH, Stage.EXECUTE)


class StageFailed(Exception):
    """A stage could not complete; `reason` is what the user reads."""

    def __init__(self, stage: Stage, reason: str):
        self.stage = stage
        self.reason = reason
        super().__init__(f"{stage.value}: {reason}")


@dataclass(frozen=True)
class Plan:
    chosen_index: int
    approach: JointTrajectoryData | None  # None when the arm is already at the execution's start
    execution: JointTrajectoryData
    gripper: np.ndarray  # per execution point


class Backends(Protocol):
    """What the executive needs from the graph; each call raises StageFailed on failure or timeout."""

    def detect(self, skill: str, timeout: float) -> KeypointSet: ...

    def sample(self, keypoints: KeypointSet, count: int, seed: int, timeout: float) -> list[TrajectoryCandidate]: ...

    def plan(self, candidates: list[TrajectoryCandidate], keypoints: KeypointSet, timeout: float) -> Plan: ...

    def execute(self, stage: Stage, trajectory: JointTrajectoryData, gripper: np.ndarray, timeout: float) -> None:
        ...

    def cancelled(self) -> bool: ...


@dataclass(frozen=True)
class ExecutiveSettings:
    candidates: int = 16
    min_keypoints: int = 3  # found keypoints needed to condition the policy
    detect_timeout: float = 5.0
    sample_timeout: float = 5.0
    feasibility_timeout: float = 10.0
    motion_margin: float = 10.0  # s beyond a trajectory's own duration

    def timeout(self, stage: Stage) -> float:
        return {Stage.DETECT: self.detect_timeout, Stage.SAMPLE: self.sample_timeout,
                Stage.FEASIBILITY: self.feasibility_timeout}[stage]


@dataclass
class TrialOutcome:
    success: bool
    reason: str = ""  # what happened, never empty once run_trial returns: the failed stage and why, or what ran
    failed_stage: Stage | None = None
    stage_times: dict[Stage, float] = field(default_factory=dict)
    keypoints: KeypointSet | None = None
    candidates: list[TrajectoryCandidate] = field(default_factory=list)
    plan: Plan | None = None
    moved: bool = False  # whether any motion was commanded


StageCallback = Callable[[Stage, str], None]


def run_trial(backends: Backends, skill: str, settings: ExecutiveSettings, seed: int = -1, dry_run: bool = False,
              on_stage: StageCallback | None = None) -> TrialOutcome:
    """Run one trial; never raises for a stage failure (the outcome says which stage failed and why; a successful
    one says which candidate ran)."""
    outcome = TrialOutcome(success=False)
    report = on_stage or (lambda stage, detail: None)
    try:
        outcome.keypoints = _timed(backends, outcome, Stage.DETECT, report, lambda: _detect(backends, skill, settings))
        outcome.candidates = _timed(backends, outcome, Stage.SAMPLE, report, lambda: backends.sample(
            outcome.keypoints, settings.candidates, seed, settings.sample_timeout))
        if not outcome.candidates:
            raise StageFailed(Stage.SAMPLE, "the policy returned no candidates")
        outcome.plan = _timed(backends, outcome, Stage.FEASIBILITY, report, lambda: backends.plan(
            outcome.candidates, outcome.keypoints, settings.feasibility_timeout))
        chosen = f"candidate {outcome.plan.chosen_index} of {len(outcome.candidates)}"
        if dry_run:
            outcome.reason = f"dry run: {chosen} is feasible; nothing moved"
            report(Stage.DONE, outcome.reason)
            outcome.success = True
            return outcome
        _move(backends, outcome, settings, report)
        outcome.reason = f"skill executed: {chosen}, to the end of its trajectory"
        report(Stage.DONE, outcome.reason)
        outcome.success = True
    except StageFailed as failure:
        outcome.failed_stage = failure.stage
        outcome.reason = str(failure)
    return outcome


def _detect(backends: Backends, skill: str, settings: ExecutiveSettings) -> KeypointSet:
    keypoints = backends.detect(skill, settings.detect_timeout)
    if skill and keypoints.skill != skill:
        raise StageFailed(Stage.DETECT, f"the perception node has skill '{keypoints.skill}' loaded, not '{skill}': "
                                        "refusing to run another task's skill")
    found = sum(k.found for k in keypoints.keypoints)
    if found < settings.min_keypoints:
        raise StageFailed(Stage.DETECT, f"only {found} of {len(keypoints.keypoints)} keypoints found "
                                        f"(need {settings.min_keypoints})")
    return keypoints


def _move(backends: Backends, outcome: TrialOutcome, settings: ExecutiveSettings, report: StageCallback) -> None:
    plan = outcome.plan
    assert plan is not None

    def motion(stage: Stage, trajectory: JointTrajectoryData, gripper: np.ndarray) -> Callable[[], None]:
        def move() -> None:
            outcome.moved = True
            backends.execute(stage, trajectory, gripper, float(trajectory.times[-1]) + settings.motion_margin)
        return move

    if plan.approach is not None and len(plan.approach.times) > 1:
        _timed(backends, outcome, Stage.APPROACH, report, motion(Stage.APPROACH, plan.approach, np.zeros(0)))
    _timed(backends, outcome, Stage.EXECUTE, report, motion(Stage.EXECUTE, plan.execution, plan.gripper))


def _timed(backends: Backends, outcome: TrialOutcome, stage: Stage, report: StageCallback, work: Callable):
    if backends.cancelled():
        raise StageFailed(stage, "cancelled before this stage started")
    report(stage, "started")
    started = time.monotonic()
    try:
        return work()
    finally:
        outcome.stage_times[stage] = time.monotonic() - started
