"""Joint-space approach planning: OMPL RRT-Connect, path simplification, dense recheck.

The straight joint-space segment is tried first (densely checked); only when it collides does RRT-Connect run.
The returned path has been rechecked every `recheck_step` rad per joint with the same collision world (which
pads obstacles by the feasibility settings' `approach_padding`); when the recheck finds a collision between
RRT-Connect's own checks, planning restarts at half the check resolution. Discrete checks are not a proof:
benchmarks/planner_bench.py rechecks every returned path at 0.002 rad without padding, against MuJoCo's ground
truth (see docs/benchmarks.md).

Start and goal must lie within the joint limits (a state beyond one is refused naming the joint, never clipped).
OMPL's random numbers are seeded from `seed` before each RRT-Connect run, so the same problem and seed replay
the same sampling (OMPL seeds one generator per sampler from a global seed generator, which `RNG.setSeed` resets;
the simplifier's time limit can still cut a replay differently on a loaded machine).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import Enum

import numpy as np
import pinocchio as pin
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from kalm_planner.collision import CollisionWorld

ou.setLogLevel(ou.LOG_WARN)


@dataclass(frozen=True)
class PlannerSettings:
    time_limit: float = 0.5  # seconds for RRT-Connect
    check_resolution: float = 0.05  # rad (joint-space L2) between collision checks of a planner motion
    recheck_step: float = 0.01  # rad, largest per-joint step of the dense recheck
    recheck_retries: int = 2  # re-plans at half the check resolution when the dense recheck fails
    simplify_time: float = 0.05  # seconds for OMPL's path simplifier
    # rad kept from the position limits by sampled states (the feasibility checker raises it to the bridges' margin)
    limit_margin: float = 1e-3
    seed: int = 1  # OMPL's seed when the caller gives none (> 0)

    def __post_init__(self) -> None:
        for name in ("time_limit", "check_resolution", "recheck_step"):
            if getattr(self, name) <= 0:
                raise ValueError(f"planner {name} must be > 0, got {getattr(self, name)}")
        check_seed("planner seed", self.seed)


MAX_SEED = 2 ** 32 - 1


def check_seed(name: str, seed: int) -> int:
    """`seed` when it is an integer in [1, 2^32 - 1] (OMPL's seeds are 32-bit and 0 is not one), else a
    ValueError naming `name`."""
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or not 1 <= seed <= MAX_SEED:
        raise ValueError(f"{name} must be an integer in [1, {MAX_SEED}], got {seed!r}")
    return int(seed)


def derived_seed(seed: int, *keys: int) -> int:
    """A seed in [1, 2^32 - 1] for the sub-problem `keys` of a request seeded with `seed` (numpy's SeedSequence),
    so that each sub-problem replays alike whatever ran before it."""
    return int(np.random.SeedSequence([seed, *keys]).generate_state(1)[0]) % MAX_SEED + 1


def seed_ompl(seed: int) -> None:
    """Reset OMPL's seed generator: every sampler created after this draws the same numbers for the same seed.
    OMPL logs an error when this happens after sampling began (it still reseeds), so its log is silenced here."""
    ou.setLogLevel(ou.LOG_NONE)
    try:
        ou.RNG.setSeed(check_seed("OMPL seed", seed))
    finally:
        ou.setLogLevel(ou.LOG_WARN)


def limits_problem(model: pin.Model, q: np.ndarray, name: str) -> str:
    """'' when q has 7 finite positions within the model's position limits, else a message naming the first
    joint that is not."""
    q = np.asarray(q, dtype=float)
    if q.shape != (model.nq,) or not np.all(np.isfinite(q)):
        return f"{name}: expected {model.nq} finite joint positions, got {q.tolist()}"
    lower, upper = model.lowerPositionLimit, model.upperPositionLimit
    outside = np.flatnonzero((q < lower) | (q > upper))
    if not len(outside):
        return ""
    joint = int(outside[0])
    return (f"{name}: joint{joint + 1} = {q[joint]:.4f} rad is outside its limits [{lower[joint]:.4f}, "
            f"{upper[joint]:.4f}]")


class PlanStatus(Enum):
    SOLVED = "solved"
    INVALID_START = "invalid_start"
    INVALID_GOAL = "invalid_goal"
    TIMEOUT = "timeout"
    RECHECK_FAILED = "recheck_failed"


@dataclass
class PlanResult:
    status: PlanStatus
    path: np.ndarray | None  # (N, 7) waypoints from start to goal when SOLVED
    message: str = ""
    planning_time: float = 0.0
    used_rrt: bool = False


def _to_array(state: ob.State, dimension: int) -> np.ndarray:
    return np.fromiter((state[i] for i in range(dimension)), dtype=float, count=dimension)


def _rrt_connect(world: CollisionWorld, q_start: np.ndarray, q_goal: np.ndarray, lower: np.ndarray,
                 upper: np.ndarray, settings: PlannerSettings, resolution: float, time_limit: float
                 ) -> np.ndarray | None:
    """RRT-Connect + simplification; the waypoint array, or None when no exact solution came in time."""
    dimension = len(q_start)
    space = ob.RealVectorStateSpace(dimension)
    bounds = ob.RealVectorBounds(dimension)
    for i in range(dimension):
        bounds.setLow(i, float(lower[i]))
        bounds.setHigh(i, float(upper[i]))
    space.setBounds(bounds)
    info = ob.SpaceInformation(space)
    info.setStateValidityChecker(lambda state: world.is_valid(_to_array(state, dimension)))
    info.setStateValidityCheckingResolution(resolution / space.getMaximumExtent())
    info.setup()
    start, goal = space.allocState(), space.allocState()
    for i in range(dimension):
        start[i], goal[i] = float(q_start[i]), float(q_goal[i])
    problem = ob.ProblemDefinition(info)
    problem.setStartAndGoalStates(start, goal)
    planner = og.RRTConnect(info)
    planner.setProblemDefinition(problem)
    planner.setup()
    try:
        planner.solve(time_limit)
        if not problem.hasExactSolution():
            return None
        path = problem.getSolutionPath()
        og.PathSimplifier(info).simplify(path, settings.simplify_time)
        return np.array([_to_array(path.getState(i), dimension) for i in range(path.getStateCount())])
    finally:
        planner.clear()
        problem.clearSolutionPaths()
        del planner, problem


def plan_joint_path(world: CollisionWorld, q_start: np.ndarray, q_goal: np.ndarray,
                    settings: PlannerSettings | None = None, time_limit: float | None = None,
                    seed: int | None = None) -> PlanResult:
    """A collision-free joint path from q_start to q_goal (both within the model's position limits; otherwise
    INVALID_START / INVALID_GOAL naming the joint). seed: OMPL's (None: the settings' seed)."""
    settings = settings or PlannerSettings()
    time_limit = settings.time_limit if time_limit is None or time_limit <= 0 else time_limit
    seed = settings.seed if seed is None else check_seed("seed", seed)
    began = time.perf_counter()
    q_start, q_goal = np.asarray(q_start, dtype=float), np.asarray(q_goal, dtype=float)
    for status, q, name in ((PlanStatus.INVALID_START, q_start, "start state"),
                            (PlanStatus.INVALID_GOAL, q_goal, "goal state")):
        problem = limits_problem(world.model, q, name)
        if problem:
            return PlanResult(status, None, problem)
    if not world.is_valid(q_start):
        return PlanResult(PlanStatus.INVALID_START, None, f"start state in collision: {world.describe(q_start)}")
    if not world.is_valid(q_goal):
        return PlanResult(PlanStatus.INVALID_GOAL, None, f"goal state in collision: {world.describe(q_goal)}")
    direct = np.stack([q_start, q_goal])
    if world.first_invalid(direct, settings.recheck_step) is None:
        return PlanResult(PlanStatus.SOLVED, direct, "straight joint path is free",
                          time.perf_counter() - began)
    model = world.model
    lower = np.minimum(model.lowerPositionLimit + settings.limit_margin, np.minimum(q_start, q_goal))
    upper = np.maximum(model.upperPositionLimit - settings.limit_margin, np.maximum(q_start, q_goal))
    resolution = settings.check_resolution
    message = ""
    for attempt in range(settings.recheck_retries + 1):
        seed_ompl(derived_seed(seed, attempt))
        remaining = time_limit - (time.perf_counter() - began)
        if remaining <= 0:
            note = f" (the last path failed the dense recheck: {message})" if message else ""
            return PlanResult(PlanStatus.TIMEOUT, None, f"RRT-Connect found no path in {time_limit:.3f} s{note}",
                              time.perf_counter() - began, used_rrt=bool(message))
        path = _rrt_connect(world, q_start, q_goal, lower, upper, settings, resolution, remaining)
        if path is None:
            return PlanResult(PlanStatus.TIMEOUT, None, f"RRT-Connect found no path in {time_limit:.3f} s",
                              time.perf_counter() - began, used_rrt=True)
        hit = world.first_invalid(path, settings.recheck_step)
        if hit is None:
            return PlanResult(PlanStatus.SOLVED, path, f"RRT-Connect path with {len(path)} waypoints",
                              time.perf_counter() - began, True)
        segment, q = hit
        message = f"dense recheck found a collision on segment {segment}: {world.describe(q)}"
        resolution /= 2
    return PlanResult(PlanStatus.RECHECK_FAILED, None, message, time.perf_counter() - began, used_rrt=True)
