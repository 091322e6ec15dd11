"""Candidate selection: try the sampled trajectories in score order, return the first executable one.

For each candidate: input check -> workspace check of the tool poses -> IK branches from the current joint
state -> per branch: execution collision check (self + boxes) -> approach: the first pose against the scene,
straight or RRT-Connect from the current state with a dense recheck -> time parameterisation -> the bridges'
own `SafetyGuard` on both trajectories. Every rejected candidate gets a `Reason` (the REASON_* codes of
kalm_msgs/srv/CheckFeasibility) and a message.

One set of limits (`kalm_planner.safety.SafetySettings`, what the bridges enforce): IK keeps more than the
bridges' joint position margin, RRT-Connect samples inside it, the approach keeps the tool inside the workspace
box, toppra keeps the joints under the velocity / acceleration fractions (`TimingSettings` scales, which may not
exceed them) and the tool under `max_tool_speed`; finally the guard checks what would be returned, so a
feasible answer is one the bridges accept (a branch the guard refuses is rejected and the search goes on).

Anytime IK: the first round gives every candidate, in order, the IK seeds of `IkSolver.seeds` (its start, the
rest posture, 8 random ones); while no candidate is feasible (or, with `check_all`, for every candidate) later
rounds go on with more random seeds per candidate (x4 per round, up to `max_ik_seeds`) until the request's time
budget is spent. Every distinct first-pose solution is a branch that is planned.

A start inside the approach padding but collision-free without it (an arm next to the object it just grasped)
plans out of it: near the start (no joint frame nor the tool farther than `start_escape_distance` from where it
is) obstacles are checked without the padding (`CollisionWorld.relax_near`); the answer's message says so.

OMPL is seeded per request (`seed`, default the planner settings' seed; per branch a seed derived from it), so
a request replays alike; the seed is in the result.

Two collision worlds: the approach world holds the boxes and the depth scene minus the keypoint regions, with a
clearance `approach_padding`; the execution world holds only the boxes and self-collision. The execution is not
checked against the depth scene on purpose: it is the segment that touches and moves the object (a drawer front
travels with the hand), so the object's pre-motion surface in the depth image would reject every real execution.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Protocol

import numpy as np

from kalm_planner.collision import Box, CollisionWorld
from kalm_planner.description import FrankaModel
from kalm_planner.ik import BranchSearch, IkSettings, IkSolver, TrajectoryIkFailure, validate_pose, validate_poses
from kalm_planner.planning import PlannerSettings, PlanStatus, check_seed, derived_seed, plan_joint_path
from kalm_planner.safety import TABLE_CENTER, TABLE_SIZE, SafetyGuard, SafetySettings, Violation, default_table
from kalm_planner.scene import PinholeIntrinsics, SceneSettings, depth_to_points, scene_obstacle_points
from kalm_planner.timing import TimedPath, TimingError, TimingSettings, ToolSpeed, retime_segments, retime_smooth
from kalm_planner.workspace import Workspace

__all__ = ["TABLE_CENTER", "TABLE_SIZE", "FeasibilityChecker", "FeasibilityResult", "FeasibilitySettings",
           "InvalidRequestError", "Reason", "Verdict", "Workspace", "check_time_limit", "default_table"]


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


@dataclass(frozen=True)
class FeasibilitySettings:
    ik: IkSettings = field(default_factory=IkSettings)
    planner: PlannerSettings = field(default_factory=PlannerSettings)
    timing: TimingSettings = field(default_factory=TimingSettings)
    scene: SceneSettings = field(default_factory=SceneSettings)
    boxes: tuple[Box, ...] = field(default_factory=lambda: (default_table(),))
    workspace: Workspace = field(default_factory=Workspace)
    # what the bridges accept (their SafetySettings); its workspace and boxes are replaced by the two above, so set
    # the bridges' to the planner's (the defaults agree)
    safety: SafetySettings = field(default_factory=SafetySettings)
    approach_padding: float = 0.01  # metres of clearance the approach keeps from boxes and the scene
    # a start inside the padding (but free without it) may move this far (m, any joint frame or the tool) unpadded
    start_escape_distance: float = 0.03
    execution_check_step: float = 0.01  # rad, per-joint step of the execution's dense collision check
    request_time_limit: float = 1.0  # seconds for all candidates of one request; later ones are not planned
    max_ik_seeds: int = 400  # IK seeds per candidate at most, over all rounds

    def __post_init__(self) -> None:
        check_time_limit("planning_time_limit", self.planner.time_limit)
        check_time_limit("request_time_limit", self.request_time_limit)
        safety, timing = self.safety, self.timing
        if self.ik.limit_margin <= safety.position_margin:
            raise ValueError(f"ik limit_margin {self.ik.limit_margin} rad must exceed the bridges' position_margin "
                             f"{safety.position_margin} rad (IK solutions would sit on the bridges' bound)")
        for scale, fraction in (("velocity_scale", "velocity_fraction"),
                                ("acceleration_scale", "acceleration_fraction")):
            if getattr(timing, scale) > getattr(safety, fraction):
                raise ValueError(f"timing {scale} {getattr(timing, scale)} exceeds the bridges' {fraction} "
                                 f"{getattr(safety, fraction)}")
        if not (self.start_escape_distance >= 0 and self.approach_padding >= 0):
            raise ValueError("start_escape_distance and approach_padding must be >= 0")
        if self.max_ik_seeds < 1:
            raise ValueError(f"max_ik_seeds must be >= 1, got {self.max_ik_seeds}")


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
    seed: int = 0  # OMPL's seed of this request (replays it)
    dropped_scene_points: int = 0  # non-finite scene points left out
    start_relaxed: bool = False  # the start lay inside the approach padding (relaxed near it)

    @property
    def success(self) -> bool:
        return self.chosen_index >= 0


@dataclass
class _Checked:
    verdict: Verdict
    approach: TimedPath | None = None
    execution: TimedPath | None = None


@dataclass
class _Search:
    """One candidate's state across the rounds."""

    poses: np.ndarray | None = None
    gripper: np.ndarray | None = None
    verdict: Verdict | None = None  # final without planning (bad input, workspace)
    ik: BranchSearch | None = None
    visited: bool = False
    problem: Verdict | None = None  # the first branch's rejection
    branches: int = 0
    feasible: _Checked | None = None

    @property
    def done(self) -> bool:
        """Nothing more to search: decided, or visited once and beyond the arm's reach for every seed."""
        return (self.verdict is not None or self.feasible is not None
                or (self.visited and self.ik is not None and self.ik.out_of_reach))


# the bridges' limits (SafetyGuard's `Violation.limit`) as rejection reasons
_GUARD_REASONS = {"joint position": Reason.JOINT_LIMITS, "joint velocity": Reason.JOINT_LIMITS,
                  "joint acceleration": Reason.JOINT_LIMITS, "tool speed": Reason.JOINT_LIMITS,
                  "workspace": Reason.WORKSPACE, "collision": Reason.COLLISION}
_DYNAMICS = {"joint velocity", "joint acceleration", "tool speed"}
RETIME_SLOWDOWN = (1.0, 0.8, 0.6)  # timing scales tried in turn when the guard finds the dynamics too fast


class FeasibilityChecker:
    """Checks candidates for one Franka model. Not thread-safe: one checker per thread."""

    def __init__(self, franka: FrankaModel, settings: FeasibilitySettings | None = None):
        self.franka = franka
        self.settings = s = settings or FeasibilitySettings()
        self.ik = IkSolver(franka, s.ik)
        self.limits = franka.description.limits
        # the bridges' guard, on the planner's boxes (the bridges know the table; obstacle boxes only add checks)
        self.guard = SafetyGuard(franka, dataclasses.replace(s.safety, workspace=s.workspace, boxes=s.boxes))
        # RRT-Connect samples inside the bridges' position margin
        self.planner_settings = dataclasses.replace(
            s.planner, limit_margin=max(s.planner.limit_margin, s.safety.position_margin))
        jacobian_data = franka.model.createData()
        self.tool_speed = ToolSpeed(lambda q: franka.tool_linear_jacobian(q, jacobian_data), s.safety.max_tool_speed)
        self._seconds: dict[str, float] = {}

    def start_state(self, q_start: np.ndarray) -> np.ndarray:
        """The arm's current positions (URDF order), checked: within the limits less the bridges' position margin
        (the bridges move nothing from beyond it); refused naming the joint otherwise, never clipped."""
        q = np.asarray(q_start, dtype=float)
        if q.shape != (7,):
            raise InvalidRequestError(f"start_state: expected 7 arm joint positions, got {q.size}")
        if not np.all(np.isfinite(q)):
            raise InvalidRequestError(f"start_state: non-finite joint positions {q.tolist()}")
        lower, upper = self.limits.lower, self.limits.upper
        outside = np.flatnonzero((q < lower) | (q > upper))
        if len(outside):
            joint = outside[0]
            raise InvalidRequestError(f"start_state: joint{joint + 1} = {q[joint]:.4f} rad is outside its limits "
                                      f"[{lower[joint]:.4f}, {upper[joint]:.4f}]")
        inner_lower, inner_upper = self.settings.safety.position_bounds(self.limits)
        inside_margin = np.flatnonzero((q < inner_lower) | (q > inner_upper))
        if len(inside_margin):
            joint = inside_margin[0]
            raise InvalidRequestError(
                f"start_state: joint{joint + 1} = {q[joint]:.4f} rad is within the bridges' "
                f"{self.settings.safety.position_margin} rad margin of its limits [{lower[joint]:.4f}, "
                f"{upper[joint]:.4f}]: the bridges refuse every trajectory from there")
        return q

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

    def _seed(self, requested: int | None) -> int:
        if requested is None or requested == 0:
            return self.settings.planner.seed
        try:
            return check_seed("seed", requested)
        except ValueError as exc:
            raise InvalidRequestError(f"request {exc} (0 = the planner's seed)") from None

    def scene_points(self, depth_m: np.ndarray, intrinsics: PinholeIntrinsics, camera_pose: np.ndarray,
                     q_start: np.ndarray, keypoints: np.ndarray | None = None) -> np.ndarray:
        """Obstacle points of a depth image (metres, NaN invalid) for the approach world."""
        depth_m = np.asarray(depth_m)
        if depth_m.ndim != 2 or depth_m.size == 0:
            raise InvalidRequestError(f"depth: expected a non-empty (H, W) image, got shape {depth_m.shape}")
        if not np.any(np.isfinite(depth_m) & (depth_m > 0)):
            raise InvalidRequestError("depth: no valid pixel (all zero/NaN); send an empty image for no scene")
        focal = np.array([intrinsics.fx, intrinsics.fy], dtype=float)
        centre = np.array([intrinsics.cx, intrinsics.cy], dtype=float)
        if not (np.all(np.isfinite(focal)) and np.all(focal > 0) and np.all(np.isfinite(centre))):
            raise InvalidRequestError(f"camera_info: focal lengths {focal.tolist()} must be finite and > 0, "
                                      f"principal point {centre.tolist()} finite")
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
        """(approach world: padded, tool kept in the workspace; execution world)."""
        s = self.settings
        approach = CollisionWorld(self.franka, s.boxes, scene_points, s.scene.resolution, s.approach_padding,
                                  workspace=s.workspace)
        execution = CollisionWorld(self.franka, s.boxes)
        return approach, execution

    @staticmethod
    def finite_scene(scene_points: np.ndarray | None) -> tuple[np.ndarray | None, int]:
        """(the finite points, how many were not); an InvalidRequestError when none of several is finite."""
        if scene_points is None:
            return None, 0
        points = np.asarray(scene_points, dtype=float).reshape(-1, 3)
        finite = np.isfinite(points).all(axis=1)
        dropped = int(len(points) - finite.sum())
        if dropped and dropped == len(points):
            raise InvalidRequestError(f"scene_points: all {dropped} points are NaN or inf")
        return points[finite], dropped

    def _start_refusal(self, q_start: np.ndarray, approach_world: CollisionWorld) -> Verdict | None:
        """Why no trajectory can leave q_start (None: it can); relaxes the padding near a start inside it."""
        tool = self.franka.tool_pose(q_start)[:3, 3]
        workspace = self.settings.workspace
        if workspace.first_outside(tool) >= 0:
            return Verdict(Reason.WORKSPACE, f"start state: tool at {np.round(tool, 3).tolist()} is outside the "
                                             f"workspace {list(workspace.lower)}..{list(workspace.upper)}: the "
                                             "bridges refuse every trajectory from there")
        if approach_world.is_valid(q_start):
            return None
        if approach_world.relax_near(q_start, self.settings.start_escape_distance):
            return None
        return Verdict(Reason.COLLISION, f"start state in collision: {approach_world.describe(q_start)}")

    def check(self, candidates: Sequence[CandidateLike | Exception], q_start: np.ndarray,
              scene_points: np.ndarray | None = None, time_limit: float | None = None,
              check_all: bool = False, seed: int | None = None) -> FeasibilityResult:
        """Try the candidates in order; the first feasible one is chosen and time-parameterised.

        candidates: in the order to try; an Exception in the list stands for a candidate that could not be
        decoded and is rejected as INVALID_INPUT with its message.
        time_limit: RRT-Connect seconds per candidate (None or 0: the settings' value; anything else outside
        (0, MAX_TIME_LIMIT] is an InvalidRequestError). check_all: keep checking after the chosen one (the verdicts
        of later candidates then say whether they were feasible too; the time budget still bounds the request).
        scene_points: non-finite ones are dropped (counted in the result), all non-finite is an error.
        seed: OMPL's seed for this request (None or 0: the planner settings' seed).
        """
        began = time.perf_counter()
        limit = self._time_limit(time_limit)
        seed = self._seed(seed)
        q_start = self.start_state(q_start)
        scene_points, dropped = self.finite_scene(scene_points)
        self._seconds = seconds = dict.fromkeys(("worlds", "ik", "execution_check", "approach", "timing",
                                                 "bridge_check"), 0.0)
        with self._stage("worlds"):
            approach_world, execution_world = self.worlds(scene_points)
        notes = [f"{dropped} non-finite scene points dropped"] if dropped else []
        refusal = self._start_refusal(q_start, approach_world)
        result = FeasibilityResult(-1, [], seconds=seconds, seed=seed, dropped_scene_points=dropped,
                                   start_relaxed=approach_world.relaxed)
        if refusal is not None:
            result.verdicts, result.message = [refusal] * len(candidates), _noted(refusal.message, notes)
            seconds["total"] = time.perf_counter() - began
            return result
        if approach_world.relaxed:
            notes.append(f"start inside the {self.settings.approach_padding:g} m approach padding: relaxed within "
                         f"{self.settings.start_escape_distance:g} m of it")
        searches = [self._prepare(candidate, q_start) for candidate in candidates]
        budget_end = began + self.settings.request_time_limit
        chosen: int | None = None
        for round_index, quota in enumerate(self._quotas(q_start)):
            for index, search in enumerate(searches):
                if (chosen is not None and not check_all) or time.perf_counter() >= budget_end:
                    break
                if search.done:
                    continue
                search.visited = True
                self._advance(search, index, quota, q_start, approach_world, execution_world, limit, budget_end,
                              seed)
                if search.feasible is not None and chosen is None:
                    chosen = index
                if round_index == 0 and search.ik is not None and not search.ik.branches:
                    with self._stage("ik"):
                        search.ik.failure()  # classify now, within the budget (later rounds only recount seeds)
            if (chosen is not None and not check_all) or time.perf_counter() >= budget_end:
                break
        with self._stage("ik"):
            result.verdicts = [self._verdict(search, chosen is not None and not check_all) for search in searches]
        seconds["total"] = time.perf_counter() - began
        if chosen is None:
            result.message = _noted(f"none of {len(candidates)} candidates is feasible", notes)
            return result
        checked = searches[chosen].feasible
        assert checked is not None and checked.approach is not None and checked.execution is not None
        result.chosen_index = chosen
        result.approach, result.execution = checked.approach, checked.execution
        result.execution_gripper = searches[chosen].gripper
        result.message = _noted(f"candidate {chosen} is feasible (approach {checked.approach.duration:.2f} s, "
                                f"execution {checked.execution.duration:.2f} s)", notes)
        return result

    def _quotas(self, q_start: np.ndarray) -> list[int]:
        """Cumulative IK seeds per candidate after each round: the solver's own seeds, then x4 per round."""
        cap = self.settings.max_ik_seeds
        quotas = [min(len(self.ik.seeds(q_start)), cap)]
        while quotas[-1] < cap:
            quotas.append(min(quotas[-1] * 4, cap))
        return quotas

    def _prepare(self, candidate: CandidateLike | Exception, q_start: np.ndarray) -> _Search:
        if isinstance(candidate, Exception):
            return _Search(verdict=Verdict(Reason.INVALID_INPUT, str(candidate)))
        try:
            poses, gripper = _candidate_poses(candidate)
        except ValueError as exc:
            return _Search(verdict=Verdict(Reason.INVALID_INPUT, str(exc)))
        workspace = self.settings.workspace
        # shrunk by IK's tolerance: the solved tool may lie that far from the pose, and the bridges check it
        outside = workspace.first_outside(poses[:, :3, 3], -self.settings.ik.position_tolerance)
        if outside >= 0:
            x, y, z = poses[outside, :3, 3]
            return _Search(verdict=Verdict(Reason.WORKSPACE, f"pose {outside} at ({x:.3f}, {y:.3f}, {z:.3f}) m is "
                                           f"outside the workspace {workspace.lower}..{workspace.upper}"))
        return _Search(poses=poses, gripper=gripper, ik=BranchSearch(self.ik, poses, q_start))

    def _advance(self, search: _Search, index: int, quota: int, q_start: np.ndarray, approach_world: CollisionWorld,
                 execution_world: CollisionWorld, time_limit: float, budget_end: float, seed: int) -> None:
        """Plan the candidate's further IK branches among its first `quota` seeds, until one is feasible."""
        assert search.ik is not None and search.gripper is not None
        while True:
            with self._stage("ik"):
                branch = search.ik.next_branch(quota, budget_end)
            remaining = budget_end - time.perf_counter()
            if branch is None or remaining <= 0:
                return
            search.branches += 1
            checked = self._check_branch(branch, search.gripper, q_start, approach_world, execution_world,
                                         min(time_limit, remaining), derived_seed(seed, index, search.branches))
            if checked.verdict.reason == Reason.NONE:
                search.feasible = checked
                return
            search.problem = search.problem or checked.verdict

    def _verdict(self, search: _Search, stopped_early: bool) -> Verdict:
        if search.verdict is not None:
            return search.verdict
        if search.feasible is not None:
            return Verdict(Reason.NONE)
        if not search.visited:
            if stopped_early:
                return Verdict(Reason.NONE)  # not checked: an earlier candidate was chosen
            return Verdict(Reason.PLANNER_TIMEOUT, "not checked: the request's time budget of "
                                                   f"{self.settings.request_time_limit:.2f} s was spent")
        if search.problem is not None:
            return search.problem
        assert search.ik is not None
        failure = search.ik.failure()
        reason = Reason.JOINT_LIMITS if failure.failure == TrajectoryIkFailure.JOINT_LIMITS else Reason.NO_IK
        return Verdict(reason, f"IK: {failure.message}")

    def _check_branch(self, execution: np.ndarray, gripper: np.ndarray, q_start: np.ndarray,
                      approach_world: CollisionWorld, execution_world: CollisionWorld, time_limit: float,
                      seed: int) -> _Checked:
        """Execution collision check, approach planning, time parameterisation and the bridges' check, for one IK
        branch of a candidate."""
        with self._stage("execution_check"):
            hit = execution_world.first_invalid(execution, self.settings.execution_check_step)
        if hit is not None:
            segment, q = hit
            return _Checked(Verdict(Reason.COLLISION, f"execution in collision near pose {segment}: "
                                    f"{execution_world.describe(q)}"))
        with self._stage("approach"):
            plan = plan_joint_path(approach_world, q_start, execution[0], self.planner_settings, time_limit, seed)
        if plan.status == PlanStatus.TIMEOUT:
            return _Checked(Verdict(Reason.PLANNER_TIMEOUT, f"approach: {plan.message}"))
        if plan.status != PlanStatus.SOLVED:
            return _Checked(Verdict(Reason.COLLISION, f"approach: {plan.message}"))
        return self._timed_and_accepted(plan.path, execution, gripper)

    def _timed_and_accepted(self, approach_path: np.ndarray, execution_path: np.ndarray, gripper: np.ndarray
                            ) -> _Checked:
        """Time-parameterise both paths and run the bridges' guard on them; when the guard finds only the
        dynamics too fast (toppra enforces its limits at grid points only), retry with slower scales."""
        violation: tuple[str, Violation] | None = None
        for slowdown in RETIME_SLOWDOWN:
            with self._stage("timing"):
                timed = self._time_parameterise(approach_path, execution_path, slowdown)
            if isinstance(timed, Verdict):
                return _Checked(timed)
            approach, execution = timed
            with self._stage("bridge_check"):
                violation = self._bridge_violation(approach, execution, gripper)
            if violation is None:
                return _Checked(Verdict(Reason.NONE), approach, execution)
            if violation[1].limit not in _DYNAMICS:
                break
        assert violation is not None
        segment, found = violation
        return _Checked(Verdict(_GUARD_REASONS.get(found.limit, Reason.INVALID_INPUT),
                                f"{segment}: the bridges would refuse it: {found}"))

    def _bridge_violation(self, approach: TimedPath, execution: TimedPath, gripper: np.ndarray
                          ) -> tuple[str, Violation] | None:
        """The first violation SafetyGuard finds in the approach (when it moves: a one-point approach is not
        sent) or the execution, each from its own start state."""
        segments = [("execution", execution, gripper)]
        if len(approach.times) > 1:
            segments.insert(0, ("approach", approach, None))
        for name, timed, values in segments:
            violations = self.guard.check_positions(timed.positions, timed.times, timed.positions[0], 0.0, values)
            if violations:
                return name, violations[0]
        return None

    @contextlib.contextmanager
    def _stage(self, name: str) -> Iterator[None]:
        """Add the block's wall time to this request's `seconds[name]`."""
        began = time.perf_counter()
        try:
            yield
        finally:
            self._seconds[name] += time.perf_counter() - began

    def _time_parameterise(self, approach_path: np.ndarray, execution_path: np.ndarray, slowdown: float = 1.0
                           ) -> tuple[TimedPath, TimedPath] | Verdict:
        timing, tool = self.settings.timing, self.tool_speed
        if slowdown != 1.0:
            timing = dataclasses.replace(timing, velocity_scale=timing.velocity_scale * slowdown,
                                         acceleration_scale=timing.acceleration_scale * slowdown)
            tool = dataclasses.replace(tool, max_speed=tool.max_speed * slowdown)
        try:
            approach = retime_segments(approach_path, self.limits, timing, tool)
            execution = retime_smooth(execution_path, self.limits, timing, tool)
        except TimingError as exc:
            return Verdict(Reason.JOINT_LIMITS, f"time parameterisation: {exc}")
        return approach, execution


def _noted(message: str, notes: list[str]) -> str:
    return f"{message} ({'; '.join(notes)})" if notes else message


def _candidate_poses(candidate: CandidateLike) -> tuple[np.ndarray, np.ndarray]:
    poses = validate_poses(candidate.poses)
    gripper = np.asarray(candidate.gripper, dtype=float)
    if gripper.shape != (len(poses),):
        raise ValueError(f"gripper: {gripper.size} values for {len(poses)} poses")
    if not np.all(np.isfinite(gripper)):
        raise ValueError("gripper: contains NaN or inf")
    if np.any((gripper < 0) | (gripper > 1)):
        index = int(np.argmax((gripper < 0) | (gripper > 1)))
        raise ValueError(f"gripper: opening {gripper[index]} at pose {index} is outside [0, 1]")
    return poses, gripper
