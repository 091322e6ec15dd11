"""One skill trial as a sequence of stages over abstract backends (no rclpy: the node supplies ROS clients).

Every stage has a time limit and fails with a reason naming the stage and the service behind it. Motion happens
only in the last two stages, after keypoints, candidates and a feasible plan exist; a cancel between or during
stages stops the trial (and the bridge stops the arm).

Watching the object (`WatchSettings.enabled`): while the arm does not touch the object (the approach, and the
execution until the tool first comes within `contact_distance` of a keypoint) the keypoints are detected again
every `period` s; an answer too thin to act on (the detector's refusal, fewer than 3 keypoints found in both
sets) is ignored. When the found keypoints moved rigidly by more than `move_threshold` or turned by more than
`turn_threshold_deg` since the plan's detection, the arm is stopped and the trial detects, samples and plans again
from where the arm is (stage `replan` says why), at most `max_replans` times. From contact on the execution is
not watched: there the part moves with the gripper. Without a tool position the execution is not watched at all.

Between those re-detections the watch asks every `verify_period` s whether the object still stands where the
plan's keypoints put it (`Backends.verify`: perception's depth-only check, a few ms, which does not hold the arm in
front of the object against it). A "moved" verdict brings the next re-detection forward; when that answer is too
thin to act on (the arm hides the object), or, in the approach, `verify_confirm` checks in a row said "moved"
before it came (a detection can take a second beside the real-time sim, the arm then being at the object), the
verdict alone stops the arm and the trial re-plans. Re-detections
run in a thread of their own (`WatchSettings.background`), so the checks go on while one takes its time.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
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
    REPLAN = "replan"  # feedback only: the object moved before contact, the trial samples and plans again
    DONE = "done"


TIMED_STAGES = (Stage.DETECT, Stage.SAMPLE, Stage.FEASIBILITY, Stage.APPROACH, Stage.EXECUTE)


class StageFailed(Exception):
    """A stage could not complete; `reason` is what the user reads."""

    def __init__(self, stage: Stage, reason: str):
        self.stage = stage
        self.reason = reason
        super().__init__(f"{stage.value}: {reason}")


class ObjectMoved(Exception):
    """The watched object moved during a motion (`stage`); the backend stopped the arm. `reason` says by how
    much."""

    def __init__(self, reason: str, stage: Stage = Stage.APPROACH):
        self.reason, self.stage = reason, stage
        super().__init__(reason)


MotionCheck = Callable[[], "ObjectMoved | None"]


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

    def execute(self, stage: Stage, trajectory: JointTrajectoryData, gripper: np.ndarray, timeout: float,
                check: MotionCheck | None = None) -> None:
        """Run the trajectory; with `check`, call it while the arm moves: when it returns an ObjectMoved, stop the
        arm and raise it."""
        ...

    def watch(self, skill: str, timeout: float) -> KeypointSet | None:
        """The keypoints detected again now, or None when the answer is not one to act on (refused, failed)."""
        ...

    def tool_position(self) -> np.ndarray | None:
        """The tool's latest measured position in the keypoints' frame; None when none is known."""
        ...

    def verify(self, skill: str, keypoints: KeypointSet, timeout: float) -> tuple[str, str] | None:
        """(verdict, reason): whether the object still stands where `keypoints` put it (`MOVED`, or "in place" /
        "unknown"); None without an answer (no such check in the graph, a failure, too slow)."""
        ...

    def cancelled(self) -> bool: ...


MOVED, IN_PLACE = "moved", "in place"  # Backends.verify's verdicts (and "unknown": too little in view)


@dataclass(frozen=True)
class WatchSettings:
    enabled: bool = False
    period: float = 0.3  # s between re-detections while watching (each takes a detection's time)
    contact_distance: float = 0.05  # m from the tool to the nearest keypoint where the execution stops watching
    move_threshold: float = 0.02  # m the keypoints' centroid may move
    turn_threshold_deg: float = 5.0  # deg they may turn
    max_replans: int = 2
    timeout: float = 2.0  # s for one re-detection; a slower answer is ignored
    verify_period: float = 0.1  # s between placement checks (Backends.verify) while watching; 0: none
    verify_timeout: float = 0.5  # s for one placement check
    background: bool = True  # re-detect in a thread of its own (placement checks go on meanwhile)
    verify_confirm: int = 3  # "moved" verdicts in a row that stop the approach without waiting for a re-detection


@dataclass(frozen=True)
class ExecutiveSettings:
    candidates: int = 16
    min_keypoints: int = 3  # found keypoints needed to condition the policy
    detect_timeout: float = 5.0
    sample_timeout: float = 5.0
    feasibility_timeout: float = 10.0
    motion_margin: float = 10.0  # s beyond a trajectory's own duration
    watch: WatchSettings = field(default_factory=WatchSettings)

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
    replans: list[str] = field(default_factory=list)  # why the trial sampled and planned again, in order


StageCallback = Callable[[Stage, str], None]


def run_trial(backends: Backends, skill: str, settings: ExecutiveSettings, seed: int = -1, dry_run: bool = False,
              on_stage: StageCallback | None = None) -> TrialOutcome:
    """Run one trial; never raises for a stage failure (the outcome says which stage failed and why; a successful
    one says which candidate ran)."""
    outcome = TrialOutcome(success=False)
    report = on_stage or (lambda stage, detail: None)
    try:
        outcome.keypoints = _timed(backends, outcome, Stage.DETECT, report, lambda: _detect(backends, skill, settings))
        while True:
            _decide(backends, outcome, settings, seed, report)
            chosen = f"candidate {outcome.plan.chosen_index} of {len(outcome.candidates)}"
            if dry_run:
                outcome.reason = f"dry run: {chosen} is feasible; nothing moved"
                report(Stage.DONE, outcome.reason)
                outcome.success = True
                return outcome
            try:
                _move(backends, outcome, settings, report, skill)
                break
            except ObjectMoved as moved:
                _replan(outcome, settings, moved, report)
                # detected again with the arm at rest: keypoints and collision scene from one frame that agrees
                # with the arm's state (a frame from during the motion shows the arm where it no longer is)
                outcome.keypoints = _timed(backends, outcome, Stage.DETECT, report,
                                           lambda: _detect(backends, skill, settings))
        outcome.reason = f"skill executed: {chosen}, to the end of its trajectory" + (
            f", after {len(outcome.replans)} re-plan(s): {'; '.join(outcome.replans)}" if outcome.replans else "")
        report(Stage.DONE, outcome.reason)
        outcome.success = True
    except StageFailed as failure:
        outcome.failed_stage = failure.stage
        outcome.reason = str(failure)
    return outcome


def _decide(backends: Backends, outcome: TrialOutcome, settings: ExecutiveSettings, seed: int,
            report: StageCallback) -> None:
    """Candidates for the outcome's keypoints and the first feasible one, from where the arm is now."""
    outcome.candidates = _timed(backends, outcome, Stage.SAMPLE, report, lambda: backends.sample(
        outcome.keypoints, settings.candidates, seed, settings.sample_timeout))
    if not outcome.candidates:
        raise StageFailed(Stage.SAMPLE, "the policy returned no candidates")
    outcome.plan = _timed(backends, outcome, Stage.FEASIBILITY, report, lambda: backends.plan(
        outcome.candidates, outcome.keypoints, settings.feasibility_timeout))


def _replan(outcome: TrialOutcome, settings: ExecutiveSettings, moved: ObjectMoved, report: StageCallback) -> None:
    """Count a re-plan and say why, or give up once max_replans are spent."""
    if len(outcome.replans) >= settings.watch.max_replans:
        raise StageFailed(moved.stage, f"the object kept moving: {moved.reason}; gave up after "
                                       f"{len(outcome.replans)} re-plan(s), the arm stopped")
    outcome.replans.append(moved.reason)
    report(Stage.REPLAN, moved.reason)


def object_motion(before: KeypointSet, after: KeypointSet) -> tuple[float, float] | None:
    """(m the centroid moved, deg turned) of the rigid motion taking the keypoints found in both sets from
    `before` to `after` (scipy's Kabsch fit); None with fewer than 3 found in both (an answer too thin to act on)."""
    from scipy.spatial.transform import Rotation

    both = [k for k, (a, b) in enumerate(zip(before.keypoints, after.keypoints, strict=True)) if a.found and b.found]
    if len(both) < 3:
        return None
    old, new = before.positions()[both], after.positions()[both]
    rotation, _ = Rotation.align_vectors(new - new.mean(axis=0), old - old.mean(axis=0))
    return float(np.linalg.norm(new.mean(axis=0) - old.mean(axis=0))), float(np.degrees(rotation.magnitude()))


class ObjectWatch:
    """A check for `execute` (`MotionCheck`): at most every `watch.period` s, detect again and compare with
    `reference`, and every `watch.verify_period` s ask whether the object is still there (`Backends.verify`); in the
    execution only until the tool first touches the object (`touching`), checked before and after each detection
    (the part may have moved with the gripper meanwhile). With `watch.background` a re-detection runs in a thread
    of its own, so that placement checks go on while it takes its time (on a loaded PC up to `watch.timeout`); call
    `close` when the motion ends. Counts what it did (`summary`)."""

    def __init__(self, backends: Backends, skill: str, reference: KeypointSet, watch: WatchSettings,
                 stage: Stage = Stage.APPROACH) -> None:
        self.backends, self.skill, self.reference, self.watch, self.stage = backends, skill, reference, watch, stage
        self.started = time.monotonic()
        self.due = self.started + watch.period
        self.verify_due = self.started + watch.verify_period
        self.contact_at: float | None = None  # s into the motion when the tool first touched the object
        self.tool_lost = False  # the watch stopped at contact_at because no tool position was known
        self.detections = self.usable = self.checks = 0
        self.suspect = ""  # the reason of a placement check that said the object moved, until a detection decides
        self.suspect_at = 0.0  # when it said so: only a detection begun later decides
        self.moved_checks = 0  # "moved" verdicts in a row
        self.pending: Future | None = None  # the running re-detection
        self.pending_at = 0.0  # when it began
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="kalm-watch") if watch.background else None

    def close(self) -> None:
        """Stop the background re-detection's thread (a running call ends on its own, within its timeout)."""
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)

    def _contact(self) -> bool:
        if self.contact_at is None and self.stage == Stage.EXECUTE:
            tool = self.backends.tool_position()
            if touching(tool, self.reference, self.watch.contact_distance):
                self.contact_at, self.tool_lost = time.monotonic() - self.started, tool is None
        return self.contact_at is not None

    def _verify(self) -> None:
        """A placement check when one is due; a "moved" verdict makes the re-detection due now."""
        if self.watch.verify_period <= 0 or time.monotonic() < self.verify_due:
            return
        answer = self.backends.verify(self.skill, self.reference, self.watch.verify_timeout)
        self.verify_due = time.monotonic() + self.watch.verify_period
        if answer is None:
            return
        self.checks += 1
        verdict, reason = answer
        if verdict != MOVED:
            self.moved_checks = 0
            if verdict == IN_PLACE:
                self.suspect = ""  # the check takes it back ("unknown", the arm in the way, does not)
            return
        self.moved_checks += 1
        if not self.suspect:
            self.suspect, self.suspect_at, self.due = reason, time.monotonic(), time.monotonic()

    def _redetected(self) -> tuple[KeypointSet | None, float] | None:
        """(answer, when it was asked) of a finished re-detection, starting one when due; None while none is."""
        if self.pending is None and time.monotonic() >= self.due:
            self.pending_at = time.monotonic()
            if self._pool is None:
                self.pending = Future()
                self.pending.set_result(self.backends.watch(self.skill, self.watch.timeout))
            else:
                self.pending = self._pool.submit(self.backends.watch, self.skill, self.watch.timeout)
        if self.pending is None or not self.pending.done():
            return None
        done, self.pending = self.pending, None
        self.detections += 1
        self.due = time.monotonic() + self.watch.period
        return done.result(), self.pending_at

    def __call__(self) -> ObjectMoved | None:
        if self._contact():
            return None
        self._verify()
        during = "the approach" if self.stage == Stage.APPROACH else "the execution, before contact"
        # In the approach no need to wait for a slow re-detection. In the execution a part can start moving
        # before the tool is within contact_distance of a keypoint (a push): there a re-detection decides.
        if self.stage == Stage.APPROACH and 0 < self.watch.verify_confirm <= self.moved_checks:
            return ObjectMoved(f"the object is no longer where it was during {during} ({self.suspect}; "
                               f"{self.moved_checks} placement checks in a row)", self.stage)
        answer = self._redetected()
        if answer is None or self._contact():
            return None
        seen, asked = answer
        decides = bool(self.suspect) and asked >= self.suspect_at  # asked after the check said "moved"
        if self.suspect and not decides:
            self.due = time.monotonic()  # asked before the check: ask again now
        motion = None if seen is None else object_motion(self.reference, seen)
        if motion is None:
            if decides:  # the object is not where it was, and the arm (or something) hides where it is now
                return ObjectMoved(f"the object is no longer where it was during {during} ({self.suspect}); "
                                   "the re-detection gave no answer to act on", self.stage)
            return None
        self.usable += 1
        if decides:
            self.suspect = ""  # a usable answer asked after the check says what happened: it decides
        moved, turned = motion
        if moved <= self.watch.move_threshold and turned <= self.watch.turn_threshold_deg:
            return None
        return ObjectMoved(f"the object moved {moved * 100:.1f} cm and turned {turned:.1f} deg during {during}",
                           self.stage)

    def summary(self) -> str:
        """What the watch did, as the feedback detail `watched: N re-detections (M usable)[, V placement checks] in
        T s[, contact at C s]` (`, no tool position at C s` where it stopped because the tool's position was not
        known; no placement checks where the graph answers none)."""
        watched = self.contact_at if self.contact_at is not None else time.monotonic() - self.started
        contact = "" if self.contact_at is None else \
            f", {'no tool position' if self.tool_lost else 'contact'} at {self.contact_at:.2f} s"
        checks = f", {self.checks} placement checks" if self.checks else ""
        return f"watched: {self.detections} re-detections ({self.usable} usable){checks} in {watched:.2f} s{contact}"


def touching(tool: np.ndarray | None, keypoints: KeypointSet, distance: float) -> bool:
    """Whether the tool is within `distance` of a found keypoint; an unknown tool position counts as touching
    (the execution is then not watched)."""
    found = keypoints.positions()[[k.found for k in keypoints.keypoints]]
    if tool is None or not len(found):
        return True
    return bool(np.min(np.linalg.norm(found - np.asarray(tool, dtype=float), axis=1)) <= distance)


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


def _move(backends: Backends, outcome: TrialOutcome, settings: ExecutiveSettings, report: StageCallback,
          skill: str = "") -> None:
    plan = outcome.plan
    assert plan is not None

    def motion(stage: Stage, trajectory: JointTrajectoryData, gripper: np.ndarray,
               check: ObjectWatch | None = None) -> Callable[[], None]:
        def move() -> None:
            outcome.moved = True
            timeout = float(trajectory.times[-1]) + settings.motion_margin
            if check is None:
                backends.execute(stage, trajectory, gripper, timeout)
                return
            try:
                backends.execute(stage, trajectory, gripper, timeout, check=check)
            finally:
                check.close()
                report(stage, check.summary())
        return move

    def check(stage: Stage) -> ObjectWatch | None:
        return ObjectWatch(backends, skill, outcome.keypoints, settings.watch, stage) if settings.watch.enabled \
            else None

    if plan.approach is not None and len(plan.approach.times) > 1:
        _timed(backends, outcome, Stage.APPROACH, report,
               motion(Stage.APPROACH, plan.approach, np.zeros(0), check(Stage.APPROACH)))
    _timed(backends, outcome, Stage.EXECUTE, report,
           motion(Stage.EXECUTE, plan.execution, plan.gripper, check(Stage.EXECUTE)))


def _timed(backends: Backends, outcome: TrialOutcome, stage: Stage, report: StageCallback, work: Callable):
    if backends.cancelled():
        raise StageFailed(stage, "cancelled before this stage started")
    report(stage, "started")
    started = time.monotonic()
    try:
        return work()
    finally:  # a stage run again after a re-plan adds to its time
        outcome.stage_times[stage] = outcome.stage_times.get(stage, 0.0) + time.monotonic() - started
