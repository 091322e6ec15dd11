"""Inverse kinematics of the Franka tool frame: damped least squares on SE(3) with Pinocchio.

One DLS run: error e = log6(T_current^-1 T_target) (tool frame), local frame Jacobian J, step
dq = J^T (J J^T + lambda I)^-1 e + (I - J^+ J) k (q_rest - q), clamped to a maximum step and projected onto the
joint limits. `IkSolver.solve` tries several seeds (the caller's, the rest posture, then random configurations);
`IkSolver.solve_trajectory` follows a sequence of poses continuously, seeding each pose with the previous solution
and rejecting a solution whose joints jump (a branch flip), retrying from other solutions of the first pose.
`BranchSearch` does the same over an unbounded stream of seeds, as far as its caller asks (the feasibility
checker's anytime rounds).

Pinocchio has no ready-made IK solver; this loop is the one its documentation shows (examples/inverse-kinematics),
plus the limits and the null-space term.
"""

from __future__ import annotations

import dataclasses
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dposv

from kalm_planner.description import READY_POSE, FrankaModel

STALL_ITERATIONS = 15  # a run whose error has not dropped 2% in this many iterations is abandoned


@dataclass(frozen=True)
class IkSettings:
    """DLS parameters. Tolerances are on the tool frame: metres and radians."""

    position_tolerance: float = 1e-4
    rotation_tolerance: float = 1e-3
    max_iterations: int = 100
    damping: float = 1e-6  # lambda of the damped pseudo-inverse
    max_step: float = 0.4  # rad, largest joint change per iteration
    null_space_gain: float = 0.05  # pull towards the rest posture, in the Jacobian's null space
    random_seeds: int = 8  # extra random seeds after the caller's seed and the rest posture
    # rad kept from every position limit: more than the bridges' safety margin (kalm_cell.safety, 0.01 rad),
    # so what the planner returns is never rejected by the bridge for touching a limit
    limit_margin: float = 0.015
    max_joint_jump: float = 0.5  # rad, largest joint change between consecutive trajectory poses
    rng_seed: int = 0


@dataclass(frozen=True)
class IkResult:
    q: np.ndarray
    success: bool
    position_error: float
    rotation_error: float
    iterations: int


class TrajectoryIkFailure(Enum):
    NONE = "none"
    UNREACHABLE = "unreachable"  # no solution found (out of reach, or none from the seeds)
    JOINT_LIMITS = "joint_limits"  # reachable only outside the joint limits
    DISCONTINUOUS = "discontinuous"  # every solution path jumps between consecutive poses


@dataclass
class TrajectoryIkResult:
    q: np.ndarray | None  # (H, 7) when success
    success: bool
    failure: TrajectoryIkFailure = TrajectoryIkFailure.NONE
    failed_index: int = -1
    message: str = ""
    attempts: list[str] = field(default_factory=list)


def validate_poses(poses: np.ndarray, name: str = "poses") -> np.ndarray:
    """(H, 4, 4) finite rigid transforms with H >= 1, or a ValueError naming the first bad pose."""
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise ValueError(f"{name}: expected (H, 4, 4) with H >= 1, got shape {poses.shape}")
    rotations = poses[:, :3, :3]
    with np.errstate(invalid="ignore"):
        orthonormal = np.abs(np.einsum("hji,hjk->hik", rotations, rotations) - np.eye(3)).max(axis=(1, 2)) <= 1e-4
        proper = np.linalg.det(np.nan_to_num(rotations)) > 0
    last_row = np.abs(poses[:, 3] - [0, 0, 0, 1]).max(axis=1) <= 1e-9
    bad = ~(np.isfinite(poses).all(axis=(1, 2)) & orthonormal & proper & last_row)
    if bad.any():
        index = int(np.argmax(bad))
        validate_pose(poses[index], f"{name}[{index}]")  # raises with the precise reason
    return poses


def validate_pose(pose: np.ndarray, name: str = "pose") -> np.ndarray:
    """A finite 4x4 rigid transform, or a ValueError that says what is wrong with it."""
    pose = np.asarray(pose, dtype=float)
    if pose.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4x4 matrix, got shape {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise ValueError(f"{name}: contains NaN or inf")
    rotation = pose[:3, :3]
    if np.abs(rotation.T @ rotation - np.eye(3)).max() > 1e-4 or np.linalg.det(rotation) < 0:
        raise ValueError(f"{name}: the rotation block is not a proper rotation matrix")
    if np.abs(pose[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1]")
    return pose


class IkSolver:
    """IK for one FrankaModel. Not thread-safe (it owns one pinocchio Data): one solver per thread."""

    def __init__(self, franka: FrankaModel, settings: IkSettings | None = None,
                 rest_posture: np.ndarray = READY_POSE):
        self.franka = franka
        self.settings = settings or IkSettings()
        self.model = franka.model
        self.data = self.model.createData()
        self.frame_id = franka.tool_frame_id
        margin = self.settings.limit_margin
        self.lower = self.model.lowerPositionLimit + margin
        self.upper = self.model.upperPositionLimit - margin
        self.rest_posture = np.clip(np.asarray(rest_posture, dtype=float), self.lower, self.upper)
        self._damping_matrix = self.settings.damping * np.eye(6)
        self.shoulder, self.max_reach = self._reach_bound()
        self._unbounded_lower, self._unbounded_upper = np.full(7, -np.inf), np.full(7, np.inf)

    def _reach_bound(self) -> tuple[np.ndarray, float]:
        """Joint 1's origin (fixed: joint 1 turns about it) and an upper bound on the tool's distance from it:
        the sum of the lengths of the links after joint 1, tool offset included (triangle inequality)."""
        model = self.model
        origin = model.jointPlacements[1].translation.copy()
        links = sum(float(np.linalg.norm(model.jointPlacements[j].translation)) for j in range(2, model.njoints))
        tool = float(np.linalg.norm(model.frames[self.frame_id].placement.translation))
        return origin, links + tool

    def reach_excess(self, target: np.ndarray) -> float:
        """How far (m) the target lies beyond the arm's reach bound; <= 0 when it may be reachable."""
        return float(np.linalg.norm(np.asarray(target)[:3, 3] - self.shoulder)) - self.max_reach

    def _error(self, q: np.ndarray, target: pin.SE3) -> np.ndarray:
        """Tool-frame error log6(T(q)^-1 T_target); also leaves the joint Jacobians of q in self.data."""
        pin.computeJointJacobians(self.model, self.data, q)
        current = pin.updateFramePlacement(self.model, self.data, self.frame_id)
        return pin.log6(current.actInv(target)).vector

    def solve_from(self, target: np.ndarray, seed: np.ndarray, respect_limits: bool = True) -> IkResult:
        """One DLS run from `seed` towards the 4x4 tool pose `target` (robot base frame)."""
        s = self.settings
        target_se3 = pin.SE3(np.asarray(target, dtype=float))
        lower, upper = (self.lower, self.upper) if respect_limits else (self._unbounded_lower, self._unbounded_upper)
        q = np.minimum(np.maximum(np.asarray(seed, dtype=float), lower), upper)
        position_tolerance_sq, rotation_tolerance_sq = s.position_tolerance ** 2, s.rotation_tolerance ** 2
        error = self._error(q, target_se3)
        best_cost, best_at = np.inf, 0
        iteration = 0
        for iteration in range(1, s.max_iterations + 1):
            position_sq, rotation_sq = float(error[:3] @ error[:3]), float(error[3:] @ error[3:])
            if position_sq < position_tolerance_sq and rotation_sq < rotation_tolerance_sq:
                break
            cost = position_sq + rotation_sq
            if cost < 0.98 * best_cost:
                best_cost, best_at = cost, iteration
            elif iteration - best_at > STALL_ITERATIONS:
                break  # stuck (at a limit or a singularity): let another seed try
            jacobian = pin.getFrameJacobian(self.model, self.data, self.frame_id, pin.LOCAL)
            step = self._dls_step(jacobian, error, q)
            largest = np.abs(step).max()
            if largest > s.max_step:
                step *= s.max_step / largest
            q = np.minimum(np.maximum(q + step, lower), upper)
            error = self._error(q, target_se3)
        position_error, rotation_error = float(np.linalg.norm(error[:3])), float(np.linalg.norm(error[3:]))
        success = position_error < s.position_tolerance and rotation_error < s.rotation_tolerance
        return IkResult(q=q, success=success, position_error=position_error, rotation_error=rotation_error,
                        iterations=iteration)

    def _dls_step(self, jacobian: np.ndarray, error: np.ndarray, q: np.ndarray) -> np.ndarray:
        """J^T (J J^T + lambda I)^-1 e plus the rest-posture pull projected into the null space of J."""
        damped = jacobian @ jacobian.T + self._damping_matrix
        pull = self.settings.null_space_gain * (self.rest_posture - q)
        # (I - J^+ J) pull = pull - J^T (J J^T + lambda I)^-1 J pull: both right-hand sides share one Cholesky
        # factorisation. LAPACK's dposv directly: numpy.linalg.solve costs 5x more on a 6x6 system.
        _, solved, info = dposv(damped, np.stack([error, jacobian @ pull], axis=1))
        if info != 0:
            solved = np.linalg.solve(damped, np.stack([error, jacobian @ pull], axis=1))
        return jacobian.T @ (solved[:, 0] - solved[:, 1]) + pull

    def seeds(self, seed: np.ndarray | None) -> list[np.ndarray]:
        """The caller's seed (if any), the rest posture, then `random_seeds` uniform configurations (the same
        ones on every call, so results are reproducible)."""
        given = [] if seed is None else [np.asarray(seed, dtype=float)]
        rest = [] if seed is not None and np.allclose(given[0], self.rest_posture) else [self.rest_posture]
        rng = np.random.default_rng(self.settings.rng_seed)
        randoms = rng.uniform(self.lower, self.upper, size=(self.settings.random_seeds, 7))
        return given + rest + list(randoms)

    def solve(self, target: np.ndarray, seed: np.ndarray | None = None, respect_limits: bool = True) -> IkResult:
        """First successful DLS run over `seeds(seed)`; the best failed run when none succeeds."""
        target = validate_pose(target, "target")
        excess = self.reach_excess(target)
        if excess > 0:
            q = self.rest_posture if seed is None else np.asarray(seed, dtype=float)
            return IkResult(q=q, success=False, position_error=excess, rotation_error=0.0, iterations=0)
        best: IkResult | None = None
        for start in self.seeds(seed):
            result = self.solve_from(target, start, respect_limits)
            if result.success:
                return result
            if best is None or result.position_error < best.position_error:
                best = result
        assert best is not None
        return best

    def solutions(self, target: np.ndarray, seed: np.ndarray | None = None, min_separation: float = 0.1
                  ) -> Iterator[IkResult]:
        """Distinct successful solutions, lazily, in seed order (the caller's seed's solution first)."""
        target = validate_pose(target, "target")
        if self.reach_excess(target) > 0:
            return
        found: list[np.ndarray] = []
        for start in self.seeds(seed):
            result = self.solve_from(target, start)
            if result.success and all(np.abs(result.q - other).max() > min_separation for other in found):
                found.append(result.q)
                yield result

    def _follow(self, poses: np.ndarray, q_first: np.ndarray) -> tuple[np.ndarray | None, int, str]:
        """Track poses[1:] from the first pose's solution; (joint path, failed index, reason)."""
        path = np.empty((len(poses), 7))
        path[0] = q_first
        for index in range(1, len(poses)):
            result = self.solve_from(poses[index], path[index - 1])
            if not result.success:
                return None, index, "no solution continuing from the previous pose"
            jump = np.abs(result.q - path[index - 1]).max()
            if jump > self.settings.max_joint_jump:
                return None, index, f"joint jump of {jump:.2f} rad from the previous pose (branch flip)"
            path[index] = result.q
        return path, -1, ""

    def seed_stream(self, seed: np.ndarray | None = None) -> Iterator[np.ndarray]:
        """`seeds(seed)`, then further uniform random configurations without end (the same on every call)."""
        yield from self.seeds(seed)
        rng = np.random.default_rng([self.settings.rng_seed, 1])
        while True:
            yield from rng.uniform(self.lower, self.upper, size=(64, 7))

    def trajectory_branches(self, poses: np.ndarray, seed: np.ndarray | None = None
                            ) -> Iterator[np.ndarray | TrajectoryIkResult]:
        """Joint paths (H, 7) that follow the (H, 4, 4) tool poses continuously within the joint limits, one per
        distinct IK solution of the first pose (the one reached from `seed` first) from `seeds(seed)`, computed
        lazily. When no branch works, the last item is a failed TrajectoryIkResult that says why.
        `BranchSearch` searches further (more seeds) on demand."""
        search = BranchSearch(self, poses, seed)
        seeds = len(self.seeds(seed))
        while (branch := search.next_branch(seeds)) is not None:
            yield branch
        if not search.branches:
            yield search.failure()

    def solve_trajectory(self, poses: np.ndarray, seed: np.ndarray | None = None) -> TrajectoryIkResult:
        """The first branch of `trajectory_branches`, or why there is none."""
        first = next(self.trajectory_branches(poses, seed))
        if isinstance(first, TrajectoryIkResult):
            return first
        return TrajectoryIkResult(q=first, success=True)

    def _classify_failure(self, pose: np.ndarray, index: int, seed: np.ndarray | None,
                          attempts: list[str] | None = None, seeds_tried: int | None = None) -> TrajectoryIkResult:
        """Tell an out-of-reach pose from one that needs a joint beyond its limit."""
        excess = self.reach_excess(pose)
        if excess > 0:
            return TrajectoryIkResult(q=None, success=False, failure=TrajectoryIkFailure.UNREACHABLE,
                                      failed_index=index, attempts=attempts or [],
                                      message=f"pose {index} is out of reach ({excess * 100:.1f} cm beyond the "
                                              f"arm's {self.max_reach:.3f} m reach from its shoulder)")
        unlimited = self.solve(pose, seed, respect_limits=False)
        if unlimited.success:
            centre = 0.5 * (self.lower + self.upper)  # revolute joints: report the angle nearest the range
            unlimited_q = unlimited.q - 2 * np.pi * np.round((unlimited.q - centre) / (2 * np.pi))
            outside = np.flatnonzero((unlimited_q < self.lower) | (unlimited_q > self.upper))
            if len(outside) == 0:  # a solution inside the limits exists, but no limited run from the seeds found it
                return TrajectoryIkResult(q=None, success=False, failure=TrajectoryIkFailure.UNREACHABLE,
                                          failed_index=index, attempts=attempts or [],
                                          message=f"pose {index}: no IK solution found within the joint limits "
                                                  f"from {seeds_tried or len(self.seeds(seed))} seeds")
            joints = ", ".join(f"joint{j + 1}={unlimited_q[j]:.2f} rad" for j in outside)
            return TrajectoryIkResult(q=None, success=False, failure=TrajectoryIkFailure.JOINT_LIMITS,
                                      failed_index=index, attempts=attempts or [],
                                      message=f"pose {index} is reachable only outside the joint limits ({joints})")
        return TrajectoryIkResult(q=None, success=False, failure=TrajectoryIkFailure.UNREACHABLE,
                                  failed_index=index, attempts=attempts or [],
                                  message=f"pose {index} is out of reach (best tool error "
                                          f"{unlimited.position_error * 100:.1f} cm, "
                                          f"{np.degrees(unlimited.rotation_error):.1f} deg)")


class BranchSearch:
    """The joint paths that follow one pose sequence, searched lazily over `IkSolver.seed_stream`: each seed whose
    DLS run reaches the first pose at a solution distinct from the ones before starts a branch, which is followed
    pose by pose (`IkSolver._follow`). The caller says how many seeds it may have tried so far, so that it can
    spread a time budget over several searches and come back for more."""

    def __init__(self, solver: IkSolver, poses: np.ndarray, seed: np.ndarray | None = None,
                 min_separation: float = 0.1):
        self.solver, self.seed, self.min_separation = solver, seed, min_separation
        self.poses = validate_poses(poses)
        self.seeds_tried = 0
        self.branches = 0  # branches yielded
        self.firsts: list[np.ndarray] = []  # distinct solutions of the first pose
        self.attempts: list[str] = []  # why each failed branch failed
        self._failed_indices: list[int] = []
        self._seeds = solver.seed_stream(seed)
        self.out_of_reach = solver.reach_excess(self.poses[0]) > 0  # no seed can help
        self._failure: TrajectoryIkResult | None = None
        self._failure_firsts = 0  # len(firsts) when _failure was classified

    def next_branch(self, max_seeds: int, deadline: float | None = None) -> np.ndarray | None:
        """The next branch among the first `max_seeds` seeds of the stream, or None when those hold no more (or
        `deadline`, a time.perf_counter() value, has passed)."""
        if self.out_of_reach:
            return None
        solver = self.solver
        while self.seeds_tried < max_seeds:
            if deadline is not None and time.perf_counter() > deadline:
                return None
            start = next(self._seeds)
            self.seeds_tried += 1
            result = solver.solve_from(self.poses[0], start)
            if not result.success or any(np.abs(result.q - other).max() <= self.min_separation
                                         for other in self.firsts):
                continue
            self.firsts.append(result.q)
            path, failed_index, reason = solver._follow(self.poses, result.q)
            if path is not None:
                self.branches += 1
                return path
            self.attempts.append(f"pose {failed_index}: {reason}")
            self._failed_indices.append(failed_index)
        return None

    def failure(self) -> TrajectoryIkResult:
        """Why no branch was found among the seeds tried so far. Classifying costs IK runs, so it is redone only
        when a new first-pose solution was found since; otherwise only its seed count is brought up to date."""
        if self._failure is None or self._failure_firsts != len(self.firsts):
            self._failure = self._classify()
            self._failure_firsts = len(self.firsts)
        elif not self.firsts:
            self._failure = dataclasses.replace(self._failure, message=re.sub(
                r"from \d+ seeds", f"from {self.seeds_tried} seeds", self._failure.message))
        return self._failure

    def _classify(self) -> TrajectoryIkResult:
        solver, poses, seed = self.solver, self.poses, self.seed
        if not self.firsts:
            return solver._classify_failure(poses[0], 0, seed, seeds_tried=self.seeds_tried)
        # Every branch failed somewhere; report the pose that the most persistent branch could not reach.
        failed_index = max(self._failed_indices)
        if not solver.solve(poses[failed_index], seed).success:
            return solver._classify_failure(poses[failed_index], failed_index, seed, list(self.attempts),
                                            self.seeds_tried)
        return TrajectoryIkResult(q=None, success=False, failure=TrajectoryIkFailure.DISCONTINUOUS,
                                  failed_index=failed_index, attempts=list(self.attempts),
                                  message=f"pose {failed_index} is reachable but no continuous joint path from "
                                          f"pose 0 reaches it ({self.attempts[-1]})")
