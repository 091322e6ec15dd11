"""Candidate selection: try the sampled trajectories in score order, return the first executable one.

For each candidate: input check -> workspace check of the tool poses -> whole-trajectory IK from the current joint
state -> execution collision check (self + boxes) -> approach: the first pose against the scene, then RRT-Connect
from the current state with a dense recheck -> (chosen one only) time parameterisation. Every rejected candidate
gets a `Reason` (the REASON_* codes of kalm_msgs/srv/CheckFeasibility) and a message.

Two collision worlds: the approach world holds the boxes and the depth scene minus the keypoint regions, with a
clearance `approach_padding`; the execution world holds only the boxes and self-collision. The execution is not
checked against the depth scene on purpose: it is the segment that touches and moves the object (a drawer front
travels with the hand), so the object's pre-motion surface in the depth image would reject every real execution.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Protocol

import numpy as np

from kalm_planner.collision import Box, CollisionWorld
from kalm_planner.description import FrankaModel
from kalm_planner.ik import IkSettings, IkSolver, TrajectoryIkFailure, TrajectoryIkResult, validate_pose, validate_poses
from kalm_planner.planning import PlannerSettings, PlanStatus, plan_joint_path
from kalm_planner.scene import PinholeIntrinsics, SceneSettings, depth_to_points, scene_obstacle_points
from kalm_planner.timing import TimedPath, TimingError, TimingSettings, retime_segments, retime_smooth
from kalm_planner.workspace import Workspace

__all__ = ["FeasibilityChecker", "FeasibilityResult", "FeasibilitySettings", "InvalidRequestError", "Reason",
           "Verdict", "Workspace", "check_time_limit", "default_table"]


class Reason(IntEnum):
    """Rejection codes; the values are kalm_msgs/srv/CheckFeasibility's REASON_* constants."""

    NONE = 0
    NO_IK = 1
    JOINT_LIMITS = 2
    WORKSPACE = 3
    COLLISION = 4
    PLANNER_TIMEOUT = 5
    INVALID_INPUT = 6


class InvalidRequestError(ValueError):
    """The request as a whole cannot be checked (bad start state, bad scene)."""


class CandidateLike(Protocol):
    poses: np.ndarray  # (H, 4, 4) tool poses in the robot base frame
    gripper: np.ndarray  # (H,)


# No request may hold the planner longer than a minute (the executive waits 10 s by default); beyond that a time
# limit is a unit mistake, and NaN would make every comparison with it false.
MAX_TIME_LIMIT = 60.0  # s


def check_time_limit(name: str, seconds: float) -> float:
    """`seconds` when finite and in (0, MAX_TIME_LIMIT], else a ValueError naming `name`."""
    if not (math.isfinite(seconds) and 0 < seconds <= MAX_TIME_LIMIT):
        raise ValueError(f"{name} must be a finite number of seconds in (0, {MAX_TIME_LIMIT:g}], got {seconds}")
    return seconds


TABLE_CENTER = (0.45, 0.0, -0.02)  # the sim cell's table (kalm_cell.sim.scene): 1.3 x 1.6 m, top at z = 0
TABLE_SIZE = (1.3, 1.6, 0.04)


def default_table() -> Box:
    """The table the robot stands on: top face at z = 0 of the base frame."""
    return Box("table", center=np.array(TABLE_CENTER), size=np.array(TABLE_SIZE), support=True)


@dataclass(frozen=True)
class FeasibilitySettings:
    ik: IkSettings = field(default_factory=IkSettings)
    planner: PlannerSettings = field(default_factory=PlannerSettings)
    timing: TimingSettings = field(default_factory=TimingSettings)
    scene: SceneSettings = field(default_factory=SceneSettings)
    boxes: tuple[Box, ...] = field(default_factory=lambda: (default_table(),))
    workspace: Workspace = field(default_factory=Workspace)
    approach_padding: float = 0.01  # metres of clearance the approach keeps from boxes and the scene
    execution_check_step: float = 0.01  # rad, per-joint step of the execution's dense collision check
    request_time_limit: float = 1.0  # seconds for all candidates of one request; later ones are not planned
    start_tolerance: float = 1e-3  # rad a start state may lie beyond a position limit (clipped to it)
    max_ik_branches: int = 4  # IK solutions of the first pose tried when a branch collides

    def __post_init__(self) -> None:
        check_time_limit("planning_time_limit", self.planner.time_limit)
        check_time_limit("request_time_limit", self.request_time_limit)


@dataclass(frozen=True)
class Verdict:
    reason: Reason
    message: str = ""


@dataclass
class FeasibilityResult:
    chosen_index: int  # -1 when none is feasible
    verdicts: list[Verdict]
    approach: TimedPath | None = None
    execution: TimedPath | None = None
    execution_gripper: np.ndarray | None = None
    message: str = ""
    seconds: dict[str, float] = field(default_factory=dict)  # wall time per stage and "total"

    @property
    def success(self) -> bool:
        return self.chosen_index >= 0


@dataclass
class _Checked:
    verdict: Verdict
    approach_path: np.ndarray | None = None
    execution_path: np.ndarray | None = None


class FeasibilityChecker:
    """Checks candidates for one Franka model. Not thread-safe: one checker per thread."""

    def __init__(self, franka: FrankaModel, settings: FeasibilitySettings | None = None):
        self.franka = franka
        self.settings = settings or FeasibilitySettings()
        self.ik = IkSolver(franka, self.settings.ik)
        self.limits = franka.description.limits
        self._seconds: dict[str, float] = {}

    def start_state(self, q_start: np.ndarray) -> np.ndarray:
        """The arm's current positions (URDF order), checked and clipped onto the limits."""
        q = np.asarray(q_start, dtype=float)
        if q.shape != (7,):
            raise InvalidRequestError(f"start_state: expected 7 arm joint positions, got {q.size}")
        if not np.all(np.isfinite(q)):
            raise InvalidRequestError(f"start_state: non-finite joint positions {q.tolist()}")
        tolerance = self.settings.start_tolerance
        outside = np.flatnonzero((q < self.limits.lower - tolerance) | (q > self.limits.upper + tolerance))
        if len(outside):
            joint = outside[0]
            raise InvalidRequestError(f"start_state: joint{joint + 1} = {q[joint]:.4f} rad is outside its limits "
                                      f"[{self.limits.lower[joint]:.4f}, {self.limits.upper[joint]:.4f}]")
        return np.clip(q, self.limits.lower, self.limits.upper)

    def keypoints(self, positions: np.ndarray) -> np.ndarray:
        """A request's keypoint positions (K, 3), checked: finite and near the workspace (`Workspace`)."""
        positions = np.asarray(positions, dtype=float).reshape(-1, 3)
        if not np.all(np.isfinite(positions)):
            raise InvalidRequestError("keypoint_positions: contains NaN or inf")
        problem = self.settings.workspace.keypoint_outside(positions)
        if problem:
            raise InvalidRequestError(f"keypoint_positions: {problem}")
        return positions

    def _time_limit(self, requested: float | None) -> float:
        """RRT-Connect seconds per candidate for a request's limit (None or 0: the settings' value)."""
        if requested is None or requested == 0:
            return self.settings.planner.time_limit
        try:
            return check_time_limit("planning_time_limit", float(requested))
        except ValueError as exc:
            raise InvalidRequestError(f"request {exc} (0 = the planner's default)") from None

    def scene_points(self, depth_m: np.ndarray, intrinsics: PinholeIntrinsics, camera_pose: np.ndarray,
                     q_start: np.ndarray, keypoints: np.ndarray | None = None) -> np.ndarray:
        """Obstacle points of a depth image (metres, NaN invalid) for the approach world."""
        depth_m = np.asarray(depth_m)
        if depth_m.ndim != 2 or depth_m.size == 0:
            raise InvalidRequestError(f"depth: expected a non-empty (H, W) image, got shape {depth_m.shape}")
        if not np.any(np.isfinite(depth_m) & (depth_m > 0)):
            raise InvalidRequestError("depth: no valid pixel (all zero/NaN); send an empty image for no scene")
        scene = self.settings.scene
        keypoints = None if keypoints is None else self.keypoints(keypoints)
        try:
            validate_pose(camera_pose, "camera_pose")
        except ValueError as exc:
            raise InvalidRequestError(str(exc)) from None
        points = depth_to_points(depth_m, intrinsics, camera_pose, scene.pixel_stride, scene.max_depth)
        return scene_obstacle_points(points, scene, self.franka, self.start_state(q_start), keypoints,
                                     camera_origin=np.asarray(camera_pose)[:3, 3])

    def worlds(self, scene_points: np.ndarray | None) -> tuple[CollisionWorld, CollisionWorld]:
        """(approach world, execution world)."""
        s = self.settings
        approach = CollisionWorld(self.franka, s.boxes, scene_points, s.scene.resolution, s.approach_padding)
        execution = CollisionWorld(self.franka, s.boxes)
        return approach, execution

    def check(self, candidates: Sequence[CandidateLike | Exception], q_start: np.ndarray,
              scene_points: np.ndarray | None = None, time_limit: float | None = None,
              check_all: bool = False) -> FeasibilityResult:
        """Try the candidates in order; the first feasible one is chosen and time-parameterised.

        candidates: in the order to try; an Exception in the list stands for a candidate that could not be
        decoded and is rejected as INVALID_INPUT with its message.
        time_limit: RRT-Connect seconds per candidate (None or 0: the settings' value; anything else outside
        (0, MAX_TIME_LIMIT] is an InvalidRequestError). check_all: keep checking after the chosen one (the verdicts
        of later candidates then say whether they were feasible too).
        """
        began = time.perf_counter()
        limit = self._time_limit(time_limit)
        q_start = self.start_state(q_start)
        self._seconds = seconds = dict.fromkeys(("worlds", "ik", "execution_check", "approach", "timing"), 0.0)
        with self._stage("worlds"):
            approach_world, execution_world = self.worlds(scene_points)
        verdicts: list[Verdict] = []
        if not approach_world.is_valid(q_start):
            message = f"start state in collision: {approach_world.describe(q_start)}"
            verdicts = [Verdict(Reason.COLLISION, message)] * len(candidates)
            return FeasibilityResult(-1, verdicts, message=message, seconds=seconds)
        chosen: tuple[int, TimedPath, TimedPath] | None = None
        budget_end = began + self.settings.request_time_limit
        for index, candidate in enumerate(candidates):
            if chosen is not None and not check_all:
                verdicts.append(Verdict(Reason.NONE, ""))
                continue
            remaining = budget_end - time.perf_counter()
            if remaining <= 0:
                verdicts.append(Verdict(Reason.PLANNER_TIMEOUT, "not checked: the request's time budget of "
                                        f"{self.settings.request_time_limit:.2f} s was spent"))
                continue
            checked = self._check_one(candidate, q_start, approach_world, execution_world, min(limit, remaining))
            if checked.verdict.reason == Reason.NONE and chosen is None:
                with self._stage("timing"):
                    timed = self._time_parameterise(checked)
                if isinstance(timed, Verdict):
                    checked = _Checked(timed)
                else:
                    chosen = (index, *timed)
            verdicts.append(checked.verdict)
        seconds["total"] = time.perf_counter() - began
        if chosen is None:
            return FeasibilityResult(-1, verdicts, message=f"none of {len(candidates)} candidates is feasible",
                                     seconds=seconds)
        index, approach, execution = chosen
        gripper = np.asarray(candidates[index].gripper, dtype=float)
        return FeasibilityResult(index, verdicts, approach, execution, gripper,
                                 f"candidate {index} is feasible (approach {approach.duration:.2f} s, "
                                 f"execution {execution.duration:.2f} s)", seconds)

    def _check_one(self, candidate: CandidateLike | Exception, q_start: np.ndarray,
                   approach_world: CollisionWorld, execution_world: CollisionWorld, time_limit: float) -> _Checked:
        if isinstance(candidate, Exception):
            return _Checked(Verdict(Reason.INVALID_INPUT, str(candidate)))
        try:
            poses = _candidate_poses(candidate)
        except ValueError as exc:
            return _Checked(Verdict(Reason.INVALID_INPUT, str(exc)))
        outside = self.settings.workspace.first_outside(poses[:, :3, 3])
        if outside >= 0:
            x, y, z = poses[outside, :3, 3]
            return _Checked(Verdict(Reason.WORKSPACE, f"pose {outside} at ({x:.3f}, {y:.3f}, {z:.3f}) m is outside "
                                    f"the workspace {self.settings.workspace.lower}..{self.settings.workspace.upper}"))
        first_problem: _Checked | None = None
        branches = self.ik.trajectory_branches(poses, seed=q_start)
        for tried in itertools.count():
            with self._stage("ik"):
                branch = next(branches, None)
            if branch is None:
                break
            if isinstance(branch, TrajectoryIkResult):  # no branch at all: why
                reason = Reason.JOINT_LIMITS if branch.failure == TrajectoryIkFailure.JOINT_LIMITS else Reason.NO_IK
                return _Checked(Verdict(reason, f"IK: {branch.message}"))
            if tried >= self.settings.max_ik_branches:
                break
            checked = self._check_branch(branch, q_start, approach_world, execution_world, time_limit)
            if checked.verdict.reason in (Reason.NONE, Reason.PLANNER_TIMEOUT):
                return checked  # a timeout spent the time budget: do not plan other branches
            first_problem = first_problem or checked
        assert first_problem is not None
        return first_problem

    def _check_branch(self, execution: np.ndarray, q_start: np.ndarray, approach_world: CollisionWorld,
                      execution_world: CollisionWorld, time_limit: float) -> _Checked:
        """Execution collision check and approach planning for one IK branch of a candidate."""
        with self._stage("execution_check"):
            hit = execution_world.first_invalid(execution, self.settings.execution_check_step)
        if hit is not None:
            segment, q = hit
            return _Checked(Verdict(Reason.COLLISION, f"execution in collision near pose {segment}: "
                                    f"{execution_world.describe(q)}"))
        with self._stage("approach"):
            plan = plan_joint_path(approach_world, q_start, execution[0], self.settings.planner, time_limit)
        if plan.status == PlanStatus.TIMEOUT:
            return _Checked(Verdict(Reason.PLANNER_TIMEOUT, f"approach: {plan.message}"))
        if plan.status != PlanStatus.SOLVED:
            return _Checked(Verdict(Reason.COLLISION, f"approach: {plan.message}"))
        return _Checked(Verdict(Reason.NONE), plan.path, execution)

    @contextlib.contextmanager
    def _stage(self, name: str) -> Iterator[None]:
        """Add the block's wall time to this request's `seconds[name]`."""
        began = time.perf_counter()
        try:
            yield
        finally:
            self._seconds[name] += time.perf_counter() - began

    def _time_parameterise(self, checked: _Checked) -> tuple[TimedPath, TimedPath] | Verdict:
        try:
            approach = retime_segments(checked.approach_path, self.limits, self.settings.timing)
            execution = retime_smooth(checked.execution_path, self.limits, self.settings.timing)
        except TimingError as exc:
            return Verdict(Reason.JOINT_LIMITS, f"time parameterisation: {exc}")
        return approach, execution


def _candidate_poses(candidate: CandidateLike) -> np.ndarray:
    poses = validate_poses(candidate.poses)
    gripper = np.asarray(candidate.gripper, dtype=float)
    if gripper.shape != (len(poses),):
        raise ValueError(f"gripper: {gripper.size} values for {len(poses)} poses")
    if not np.all(np.isfinite(gripper)):
        raise ValueError("gripper: contains NaN or inf")
    return poses
