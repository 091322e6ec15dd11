"""Planner benchmark on generated problems: success on the solvable ones, bridge acceptance, dense recheck, time.

The generator knows nothing of the planner's IK, seeds or planning: a problem is a start configuration near the
ready pose (each joint within 1 rad), a goal configuration drawn uniformly within the joint limits with its tool
over the table, and a 48-pose execution: the tool poses (forward kinematics) of a short straight joint motion from
the goal, so one continuous IK branch is known to exist. Obstacles come from the arm's geometry:

- table: the table only.
- between: a 20-40 cm box standing on the table between the start's and the goal's tool positions.
- between_points: the same kind of box, given to the planner as its surface points (1 cm apart) in the scene.
- elbow: a floating 10-20 cm box beside the goal configuration's elbow (other IK branches swing into it).
- start_near: a 8-15 cm box 1-8 mm from the arm at its start (inside the 1 cm approach padding, as after a grasp).
- hold: the table only; the execution stops half-way for 6 poses that repeat to within 1e-7 rad (a recorded
  gripper action: the policy learns such near-repeats from its demos).

Solvable: the known execution is free of every collision (0.0015 rad steps, no padding), its first configuration
clear of the padding, and an oracle (OMPL RRT-Connect, 5 s, in the padded world with the tool kept in the
workspace, relaxed near a start inside the padding, rechecked densely) connects the start to it; or the planner's
own answer passes every recheck below (it found another branch, which proves the problem solvable).

Each problem is asked of `FeasibilityChecker` with the planner node's default settings (0.2 s of RRT-Connect per
branch, 1 s per request). Every answer returned as feasible is rechecked: its approach and execution every
0.0015 rad per joint without padding against the primitive robot model and the STL mesh model (table and the box
as a primitive), and the bridges' `SafetyGuard` (kalm_cell.safety, default settings) on both trajectories after
the ROS message round trip (kalm_msgs_py), the approach from the start and the execution from the approach's end.

    python -m benchmarks.planner_problems [--problems 60] [--classes all] [--seed 0] [--json PATH]
    python -m benchmarks.planner_problems --skill-demos SKILL/demos   # recorded demos as candidates instead

`--skill-demos`: a skill's training demos (`kalm export-demos`, *.npz) as candidates from the home pose, the way
the policy's samples reach the planner: each demo from its start, 20% and 40% in, resampled to 48 poses, as
recorded and shifted by 1 cm noise (3 draws); feasible, and accepted by the guard.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from ompl import base as ob
from ompl import geometric as og
from tqdm import tqdm

from kalm_cell.safety import SafetyGuard
from kalm_msgs_py.trajectory import JointTrajectoryData, data_to_joint_trajectory, joint_trajectory_to_data
from kalm_planner.collision import Box, CollisionWorld
from kalm_planner.description import READY_POSE, FrankaDescription, FrankaModel, load_franka
from kalm_planner.feasibility import FeasibilityChecker, FeasibilitySettings, default_table
from kalm_planner.planning import PlannerSettings
from kalm_planner.timing import TimedPath
from kalm_planner.workspace import Workspace

CLASSES = ("table", "between", "between_points", "elbow", "start_near", "hold")
RECHECK_STEP = 0.0015  # rad per joint
PADDING = 0.01  # the planner's approach padding (m)
ESCAPE = 0.03  # the planner's start_escape_distance (m)
HORIZON = 48
GOAL_REGION = (np.array([0.25, -0.5, 0.05]), np.array([0.8, 0.5, 0.6]))  # tool of the goal, base frame
IK_MARGIN = 0.015  # rad: the goal's configurations stay this far inside the limits (as IK solutions do)


@dataclass
class Problem:
    kind: str
    start: np.ndarray  # (7,) URDF order
    execution: np.ndarray  # (H, 7): one continuous joint path through the poses (the generator's)
    poses: np.ndarray  # (H, 4, 4) tool poses in the base frame
    gripper: np.ndarray  # (H,)
    box: Box | None = None  # the obstacle (its true shape)
    as_points: bool = False  # the planner sees the box as scene points

    @property
    def boxes(self) -> tuple[Box, ...]:
        """The obstacles as they are (the recheck's)."""
        return (default_table(),) + ((self.box,) if self.box is not None else ())

    @property
    def planner_boxes(self) -> tuple[Box, ...]:
        return (default_table(),) + ((self.box,) if self.box is not None and not self.as_points else ())

    def scene_points(self) -> np.ndarray | None:
        return surface_points(self.box) if self.as_points and self.box is not None else None


@dataclass
class Candidate:
    poses: np.ndarray
    gripper: np.ndarray


def surface_points(box: Box, spacing: float = 0.01) -> np.ndarray:
    """Points on the box's faces (except the bottom one, on which a box on the table stands) every `spacing` m."""
    half = box.size / 2
    faces = []
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        grids = [np.linspace(-half[a], half[a], max(2, int(np.ceil(box.size[a] / spacing)) + 1)) for a in others]
        u, v = np.meshgrid(*grids, indexing="ij")
        for sign in (-1.0, 1.0):
            if axis == 2 and sign < 0:
                continue
            face = np.zeros((u.size, 3))
            face[:, others[0]], face[:, others[1]], face[:, axis] = u.ravel(), v.ravel(), sign * half[axis]
            faces.append(face)
    return np.concatenate(faces) @ box.rotation.T + box.center


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def dense(path: np.ndarray, step: float = RECHECK_STEP) -> np.ndarray:
    """The piecewise-linear joint path sampled so that no joint moves more than `step` between samples."""
    path = np.asarray(path, dtype=float)
    parts = [path[:1]]
    for a, b in zip(path[:-1], path[1:], strict=True):
        count = max(1, int(np.ceil(np.abs(b - a).max() / step)))
        parts.append(a + np.outer(np.arange(1, count + 1) / count, b - a))
    return np.concatenate(parts)


def all_free(world: CollisionWorld, path: np.ndarray) -> bool:
    return all(world.is_valid(q) for q in dense(path))


class Generator:
    """Random problems of one Franka model (forward kinematics and the collision model only)."""

    def __init__(self, franka: FrankaModel):
        self.franka = franka
        self.data = franka.model.createData()
        limits = franka.description.limits
        self.lower, self.upper = limits.lower, limits.upper
        self.workspace = Workspace()
        self.table = CollisionWorld(franka, (default_table(),))
        self.table_padded = CollisionWorld(franka, (default_table(),), padding=PADDING)

    def joint_origins(self, q: np.ndarray) -> np.ndarray:
        """(8, 3): the frames of joints 1-7 and the tool."""
        pin.framesForwardKinematics(self.franka.model, self.data, q)
        return np.array([self.data.oMi[j].translation for j in range(1, 8)]
                        + [self.data.oMf[self.franka.tool_frame_id].translation])

    def tool(self, q: np.ndarray) -> np.ndarray:
        return self.franka.tool_pose(q, self.data)

    def _tool_ok(self, position: np.ndarray, low: float = 0.05) -> bool:
        return self.workspace.first_outside(position, -0.002) < 0 and position[2] >= low

    def start(self, rng: np.random.Generator) -> np.ndarray:
        while True:
            q = np.clip(READY_POSE + rng.uniform(-1.0, 1.0, 7), self.lower + 0.05, self.upper - 0.05)
            if self._tool_ok(self.tool(q)[:3, 3]) and self.table_padded.is_valid(q):
                return q

    def execution(self, rng: np.random.Generator) -> np.ndarray:
        while True:
            q = rng.uniform(self.lower + 0.1, self.upper - 0.1)
            position = self.tool(q)[:3, 3]
            if not (np.all(position >= GOAL_REGION[0]) and np.all(position <= GOAL_REGION[1])):
                continue
            path = np.linspace(q, q + rng.uniform(-0.15, 0.15, 7), HORIZON)
            if np.any(path < self.lower + IK_MARGIN) or np.any(path > self.upper - IK_MARGIN):
                continue
            tools = np.array([self.tool(p)[:3, 3] for p in path])
            if np.linalg.norm(tools[-1] - tools[0]) < 0.03 or any(not self._tool_ok(t, 0.01) for t in tools):
                continue
            if self.table_padded.is_valid(path[0]) and all_free(self.table, path):
                return path

    def fits(self, box: Box, start: np.ndarray, execution: np.ndarray, start_padded: bool = True) -> bool:
        """Start free of the box (clear of the padding unless not `start_padded`), the execution free of it and
        its first configuration clear of the padding."""
        # quick rejection first: a joint frame (or the tool) within 5 cm of the box
        for q in (start, execution[0], execution[-1]):
            if box.contains(self.joint_origins(q), margin=0.05).any():
                return False
        padded = CollisionWorld(self.franka, (default_table(), box), padding=PADDING)
        if not padded.is_valid(execution[0]):
            return False
        plain = CollisionWorld(self.franka, (default_table(), box))
        return (padded if start_padded else plain).is_valid(start) and all_free(plain, execution)

    def problem(self, kind: str, rng: np.random.Generator, tries: int = 200) -> Problem:
        if kind not in CLASSES:
            raise ValueError(f"problem class {kind!r}: one of {CLASSES}")
        for _ in range(tries):
            start = self.start(rng)
            if kind == "start_near":
                box = self._near_start(rng, start)
                if box is None:
                    continue
                for _ in range(20):
                    execution = self.execution(rng)
                    if self.fits(box, start, execution, start_padded=False):
                        return self._make(kind, start, execution, box)
                continue
            execution = self.execution(rng)
            if kind == "table":
                return self._make(kind, start, execution, None)
            if kind == "hold":
                middle = HORIZON // 2
                held = execution[middle] + rng.normal(0.0, 1e-7, (6, 7))
                execution = np.concatenate([execution[:middle], held, execution[middle + 1:]])[:HORIZON]
                return self._make(kind, start, execution, None)
            for _ in range(20):
                box = self._between(rng, start, execution) if kind.startswith("between") else \
                    self._by_elbow(rng, execution[0])
                if box is not None and self.fits(box, start, execution):
                    return self._make(kind, start, execution, box)
        raise RuntimeError(f"no {kind} problem in {tries} tries")

    def _make(self, kind: str, start: np.ndarray, execution: np.ndarray, box: Box | None) -> Problem:
        poses = np.array([self.tool(q) for q in execution])
        return Problem(kind, start, execution, poses, np.ones(len(poses)), box, as_points=kind.endswith("_points"))

    def _between(self, rng: np.random.Generator, start: np.ndarray, execution: np.ndarray) -> Box | None:
        a, b = self.tool(start)[:3, 3], self.tool(execution[0])[:3, 3]
        if np.linalg.norm((b - a)[:2]) < 0.3:
            return None
        size = rng.uniform(0.2, 0.4, 3)
        middle = (a + b) / 2
        yaw = float(np.arctan2(b[1] - a[1], b[0] - a[0]))
        return Box("obstacle", np.array([middle[0], middle[1], size[2] / 2]), size, _yaw(yaw))

    def _by_elbow(self, rng: np.random.Generator, q_goal: np.ndarray) -> Box | None:
        elbow = self.joint_origins(q_goal)[3]  # joint 4's frame
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        size = rng.uniform(0.1, 0.2)
        centre = elbow + direction * (size / 2 + rng.uniform(0.08, 0.14))
        if centre[2] - size / 2 < 0.02:
            return None  # floating, not on the table
        return Box("obstacle", centre, np.full(3, size), _yaw(float(rng.uniform(-np.pi, np.pi))))

    def _near_start(self, rng: np.random.Generator, start: np.ndarray) -> Box | None:
        """A box whose face is 1-8 mm from the arm at the start (bisection on its distance along a direction)."""
        origins = self.joint_origins(start)
        point = origins[int(rng.integers(3, 8))]
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        size = rng.uniform(0.08, 0.15)
        rotation = _yaw(float(rng.uniform(-np.pi, np.pi)))

        def box(offset: float) -> Box:
            return Box("obstacle", point + direction * (size / 2 + offset), np.full(3, size), rotation)

        def free(offset: float) -> bool:
            return CollisionWorld(self.franka, (default_table(), box(offset))).is_valid(start)

        low, high = 0.0, 0.3
        if free(low) or not free(high):
            return None
        for _ in range(14):
            middle = (low + high) / 2
            low, high = (low, middle) if free(middle) else (middle, high)
        near = box(high + rng.uniform(0.001, 0.008))
        if near.center[2] - size / 2 < 0.01 or not free(high):
            return None
        padded = CollisionWorld(self.franka, (default_table(), near), padding=PADDING)
        plain = CollisionWorld(self.franka, (default_table(), near))
        return near if plain.is_valid(start) and not padded.is_valid(start) else None


class OracleWorld:
    """The oracle's validity, built here from the collision model: clear of the padding, or (for a start inside
    it) free without it while no joint frame nor the tool moved more than ESCAPE from the start; the tool in
    the workspace box."""

    def __init__(self, generator: Generator, problem: Problem):
        self.generator = generator
        franka = generator.franka
        self.padded = CollisionWorld(franka, problem.boxes, padding=PADDING)
        self.plain = CollisionWorld(franka, problem.boxes)
        self.near_start = not self.padded.is_valid(problem.start)
        self.start_origins = generator.joint_origins(problem.start)

    def valid(self, q: np.ndarray) -> bool:
        origins = self.generator.joint_origins(q)
        if self.generator.workspace.first_outside(origins[-1]) >= 0:
            return False
        if self.padded.is_valid(q):
            return True
        moved = np.linalg.norm(origins - self.start_origins, axis=1).max()
        return bool(self.near_start and moved <= ESCAPE and self.plain.is_valid(q))

    def path_free(self, path: np.ndarray) -> bool:
        return all(self.valid(q) for q in dense(path))


def oracle_solvable(generator: Generator, problem: Problem, seconds: float = 5.0) -> bool:
    """Whether OMPL's RRT-Connect (run here, not through the planner) connects the start to the known execution's
    first configuration in the oracle's world, within the joints' IK margins."""
    world = OracleWorld(generator, problem)
    goal = problem.execution[0]
    if not (world.valid(problem.start) and world.valid(goal)):
        return False
    if world.path_free(np.stack([problem.start, goal])):
        return True
    space = ob.RealVectorStateSpace(7)
    bounds = ob.RealVectorBounds(7)
    for i in range(7):
        bounds.setLow(i, float(generator.lower[i] + IK_MARGIN))
        bounds.setHigh(i, float(generator.upper[i] - IK_MARGIN))
    space.setBounds(bounds)
    info = ob.SpaceInformation(space)
    info.setStateValidityChecker(lambda state: world.valid(np.array([state[i] for i in range(7)])))
    info.setStateValidityCheckingResolution(0.01 / space.getMaximumExtent())
    info.setup()
    start, target = space.allocState(), space.allocState()
    for i in range(7):
        start[i], target[i] = float(problem.start[i]), float(goal[i])
    definition = ob.ProblemDefinition(info)
    definition.setStartAndGoalStates(start, target)
    planner = og.RRTConnect(info)
    planner.setProblemDefinition(definition)
    planner.setup()
    planner.solve(seconds)
    if not definition.hasExactSolution():
        return False
    path = definition.getSolutionPath()
    return world.path_free(np.array([[path.getState(k)[i] for i in range(7)] for k in range(path.getStateCount())]))


@dataclass
class Outcome:
    kind: str
    oracle: bool  # the oracle solved it
    solved: bool
    seconds: float
    verdict: str = ""
    bridge_refusal: str = ""  # the first violation SafetyGuard found, "" when accepted
    approach_collision: dict = field(default_factory=dict)  # model -> bool
    execution_collision: dict = field(default_factory=dict)
    configurations: int = 0

    @property
    def verified(self) -> bool:
        """Returned, accepted by the bridges' guard and free of collisions on the dense recheck."""
        return (self.solved and not self.bridge_refusal and not any(self.approach_collision.values())
                and not any(self.execution_collision.values()))

    @property
    def solvable(self) -> bool:
        return self.oracle or self.verified


class Recheck:
    """The independent checks of a returned answer: dense collision recheck and the bridges' guard."""

    def __init__(self, franka: FrankaModel):
        self.franka = franka
        self.meshes = load_franka(FrankaDescription(collision_geometry="meshes"))
        self.guard = SafetyGuard(franka)

    def collisions(self, problem: Problem, path: np.ndarray) -> tuple[dict, int]:
        samples = dense(path)
        found = {}
        for name, model in (("primitives", self.franka), ("meshes", self.meshes)):
            world = CollisionWorld(model, problem.boxes)
            found[name] = not all(world.is_valid(q) for q in samples)
        return found, len(samples)

    def bridge_refusal(self, problem: Problem, approach: TimedPath, execution: TimedPath) -> str:
        segments = [("execution", execution, approach.positions[-1], problem.gripper)]
        if len(approach.times) > 1:  # the executive sends no one-point approach
            segments.insert(0, ("approach", approach, problem.start, None))
        for name, timed, current, gripper in segments:
            data = JointTrajectoryData(self.guard.joint_names, timed.positions, timed.times, timed.velocities,
                                       timed.accelerations)
            received = joint_trajectory_to_data(data_to_joint_trajectory(data))
            violations = self.guard.check(received, current, 0.0, gripper)
            if violations:
                return f"{name}: {violations[0]}"
        return ""


def planner_settings(problem: Problem) -> FeasibilitySettings:
    """The planner node's defaults (config/planner.yaml), with the problem's box as an obstacle box."""
    return FeasibilitySettings(planner=PlannerSettings(time_limit=0.2), boxes=problem.planner_boxes,
                               request_time_limit=1.0)


def run(franka: FrankaModel, problem: Problem, recheck: Recheck, oracle: bool) -> Outcome:
    checker = FeasibilityChecker(franka, planner_settings(problem))
    began = time.perf_counter()
    result = checker.check([Candidate(problem.poses, problem.gripper)], problem.start, problem.scene_points())
    seconds = time.perf_counter() - began
    outcome = Outcome(problem.kind, oracle, result.success, seconds,
                      result.verdicts[0].message if result.verdicts else result.message)
    if not result.success:
        return outcome
    outcome.bridge_refusal = recheck.bridge_refusal(problem, result.approach, result.execution)
    outcome.approach_collision, approach_count = recheck.collisions(problem, result.approach.positions)
    outcome.execution_collision, execution_count = recheck.collisions(problem, result.execution.positions)
    outcome.configurations = approach_count + execution_count
    return outcome


def summary(outcomes: Sequence[Outcome]) -> dict:
    solvable = [o for o in outcomes if o.solvable]
    returned = [o for o in outcomes if o.solved]
    times = np.array([o.seconds for o in solvable]) * 1e3
    return {
        "problems": len(outcomes), "solvable": len(solvable), "oracle_solvable": sum(o.oracle for o in outcomes),
        "solved_of_solvable": sum(o.solved for o in solvable),
        "solved_within_1s": sum(o.solved and o.seconds <= 1.0 for o in solvable), "returned": len(returned),
        "solved_beyond_oracle": sum(o.solved and not o.oracle for o in outcomes),
        "bridge_refusals": sum(bool(o.bridge_refusal) for o in returned),
        "approach_collisions": {m: sum(o.approach_collision.get(m, False) for o in returned)
                                for m in ("primitives", "meshes")},
        "execution_collisions": {m: sum(o.execution_collision.get(m, False) for o in returned)
                                 for m in ("primitives", "meshes")},
        "configurations": sum(o.configurations for o in returned),
        "ms_per_request_solvable": ({"median": float(np.median(times)), "p90": float(np.percentile(times, 90)),
                                     "max": float(times.max())} if len(times) else {}),
        "over_1s": int(np.sum(times > 1000.0)),
        "missed": [o.verdict for o in solvable if not o.solved],
        "refusals": [o.bridge_refusal for o in returned if o.bridge_refusal],
    }


def skill_demo_candidates(folder: str, rng: np.random.Generator) -> list[Candidate]:
    from pathlib import Path

    from kalm_policy.dataset import resample

    candidates = []
    for path in sorted(Path(folder).glob("*.npz")):
        demo = np.load(path)
        for fraction in (0.0, 0.2, 0.4):
            start = int(fraction * len(demo["ee_poses"]))
            poses, gripper = resample(demo["ee_poses"][start:], demo["gripper"][start:], HORIZON)
            for draw in range(4):
                shifted = poses.copy()
                if draw:
                    shifted[:, :3, 3] += rng.normal(0.0, 0.01, 3)
                candidates.append(Candidate(shifted, np.clip(gripper, 0.0, 1.0)))
    return candidates


def bench_skill_demos(franka: FrankaModel, recheck: Recheck, folder: str, seed: int) -> dict:
    checker = FeasibilityChecker(franka, FeasibilitySettings(planner=PlannerSettings(time_limit=0.2)))
    feasible, accepted, seconds, raised = 0, 0, [], []
    candidates = skill_demo_candidates(folder, np.random.default_rng(seed))
    for candidate in tqdm(candidates, desc="skill demos", leave=False):
        try:
            result = checker.check([candidate], READY_POSE)
        except Exception as exc:  # noqa: BLE001 - counted: a request the planner could not answer
            raised.append(f"{type(exc).__name__}: {exc}")
            continue
        seconds.append(result.seconds["total"])
        if not result.success:
            continue
        feasible += 1
        problem = Problem("demo", READY_POSE, result.execution.positions, candidate.poses, candidate.gripper)
        with contextlib.suppress(ValueError):  # not even a valid trajectory message (NaN or inf): refused
            accepted += not recheck.bridge_refusal(problem, result.approach, result.execution)
    return {"candidates": len(candidates), "feasible": feasible, "accepted": accepted, "raised": raised,
            "ms_median": float(np.median(seconds) * 1e3) if seconds else float("nan")}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", type=int, default=60, help="problems per class")
    parser.add_argument("--classes", nargs="+", default=["all"], help=f"some of {CLASSES}, or all")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--oracle-seconds", type=float, default=5.0)
    parser.add_argument("--json", help="also write the figures (and every miss and refusal) to this file")
    parser.add_argument("--skill-demos", help="a skill's demos folder: its recorded demos as candidates instead")
    args = parser.parse_args(argv)
    if args.skill_demos:
        franka = load_franka()
        figures = bench_skill_demos(franka, Recheck(franka), args.skill_demos, args.seed)
        print(f"skill demos: {figures['feasible']}/{figures['candidates']} feasible, {figures['accepted']} accepted "
              f"by the bridges' guard; {len(figures['raised'])} requests raised; median "
              f"{figures['ms_median']:.0f} ms per request", flush=True)
        write_json(args.json, figures)
        return 0
    classes = CLASSES if args.classes == ["all"] else tuple(args.classes)
    franka = load_franka()
    generator, recheck = Generator(franka), Recheck(franka)
    figures = {}
    for kind in classes:
        outcomes = []
        for index in tqdm(range(args.problems), desc=kind, leave=False):
            rng = np.random.default_rng([args.seed, CLASSES.index(kind), index])
            problem = generator.problem(kind, rng)
            outcomes.append(run(franka, problem, recheck, oracle_solvable(generator, problem, args.oracle_seconds)))
        figures[kind] = stats = summary(outcomes)
        timing = stats["ms_per_request_solvable"]
        print(f"{kind}: solved {stats['solved_of_solvable']}/{stats['solvable']} solvable, "
              f"{stats['solved_within_1s']} within 1 s ({stats['problems']} problems, oracle "
              f"{stats['oracle_solvable']}); bridge refusals "
              f"{stats['bridge_refusals']}/{stats['returned']}; collisions on the {RECHECK_STEP} rad recheck "
              f"approach {stats['approach_collisions']}, execution {stats['execution_collisions']} "
              f"({stats['configurations']} configurations); ms per solvable request median "
              f"{timing.get('median', float('nan')):.0f} p90 {timing.get('p90', float('nan')):.0f} "
              f"max {timing.get('max', float('nan')):.0f} ({stats['over_1s']} over 1 s)", flush=True)
    write_json(args.json, figures)
    return 0


def write_json(path: str | None, figures: dict) -> None:
    if path:
        with open(path, "w") as stream:
            json.dump(figures, stream, indent=1)


if __name__ == "__main__":
    raise SystemExit(main())
