"""Planning a task's scripted expert: its object-frame waypoints, solved with the planner's IK, timed, checked.

A task's expert (`TaskSpec.expert`, kalm_cell/sim/expert_scripts.py) is a short list of `Waypoint`s (tool pose in
the object frame O, gripper opening on arrival, tool speed on the way there). `plan_expert` maps them to the world
with the scene's object pose, interpolates straight tool paths (1 cm / 3 deg steps, rotations by slerp), solves
them with `kalm_planner.ik.IkSolver.solve_trajectory` (continuous, no branch flips), and times the joint path
within half the velocity limits. The result is an ordinary joint trajectory that goes through the same limit check
and execution as a trajectory sent to the bridge.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from kalm_cell.safety import SafetySettings
from kalm_cell.sim.cell import SimCell
from kalm_cell.sim.expert_scripts import Waypoint
from kalm_cell.sim.limits import CheckedTrajectory, TrajectoryRejected
from kalm_planner.collision import CollisionWorld
from kalm_planner.description import FrankaDescription, FrankaModel, load_franka
from kalm_planner.feasibility import default_table
from kalm_planner.ik import IkSettings, IkSolver, TrajectoryIkResult
from kalm_planner.timing import TimingSettings, retime_segments

POSITION_STEP = 0.01  # m between interpolated tool poses
ROTATION_STEP = np.radians(3.0)
ROTATION_SPEED = 1.0  # rad/s of the tool
VELOCITY_FRACTION = 0.5  # of each joint's velocity limit
ACCELERATION_FRACTION = 0.5  # of each joint's acceleration limit
IK_LIMIT_MARGIN = 2 * SafetySettings().position_margin  # rad: solutions stay inside the safety layer's margin
COLLISION_STEP = SafetySettings().collision_step  # rad between the collision checks of a path


class ExpertFailure(RuntimeError):
    """The expert's path has no continuous IK solution in this scene."""


@lru_cache(maxsize=4)
def _franka_model(variant: str) -> FrankaModel:
    return load_franka(FrankaDescription(variant=variant))


def ik_solver(variant: str = "fr3") -> IkSolver:
    """The planner's IK for the description variant: the one place the experts get IK from.

    A fresh solver per plan: its random restarts then depend on nothing but the scene, so a seed's demo is
    reproducible.
    """
    return IkSolver(_franka_model(variant), IkSettings(limit_margin=IK_LIMIT_MARGIN))


@dataclass(frozen=True)
class ExpertPlan:
    names: tuple[str, ...]  # the graph's arm joint names
    positions: np.ndarray  # (N, 7)
    times: np.ndarray  # (N,)
    gripper: np.ndarray  # (N,)
    tool_poses: np.ndarray  # (N, 4, 4) world


def _densify(start: np.ndarray, waypoints: list[Waypoint], object_pose: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World tool poses (M, 4, 4), minimum durations (M,) and gripper openings (M,) along the waypoints."""
    poses, durations, grippers = [], [], []
    previous, previous_gripper = start, None
    for waypoint in waypoints:
        target = _world_pose(object_pose, waypoint)
        distance = np.linalg.norm(target[:3, 3] - previous[:3, 3])
        rotations = Rotation.from_matrix(np.stack([previous[:3, :3], target[:3, :3]]))
        angle = (rotations[0].inv() * rotations[1]).magnitude()
        steps = max(1, int(np.ceil(max(distance / POSITION_STEP, angle / ROTATION_STEP))))
        fractions = np.arange(1, steps + 1) / steps
        slerp = Slerp([0.0, 1.0], rotations)(fractions).as_matrix()
        segment_time = max(distance / waypoint.speed, angle / ROTATION_SPEED, waypoint.min_duration)
        start_gripper = waypoint.gripper if previous_gripper is None else previous_gripper
        for fraction, rotation in zip(fractions, slerp, strict=True):
            pose = np.eye(4)
            pose[:3, :3] = rotation
            pose[:3, 3] = previous[:3, 3] + fraction * (target[:3, 3] - previous[:3, 3])
            poses.append(pose)
            durations.append(segment_time / steps)
            grippers.append(start_gripper + fraction * (waypoint.gripper - start_gripper))
        previous, previous_gripper = target, waypoint.gripper
    return np.stack(poses), np.asarray(durations), np.asarray(grippers)


def plan_expert(cell: SimCell) -> ExpertPlan:
    """The task expert's joint trajectory for the cell's current scene (from the current arm state).

    The first waypoint is reached by a smooth joint-space move (free space above the table); the rest are
    straight tool paths solved continuously from there.
    """
    waypoints = cell.task.expert(cell)
    try:
        return _plan(cell, waypoints)
    except ExpertFailure as first_failure:
        # The fingers are symmetric: the same grasp turned half a turn about the approach axis shifts joint 7
        # by pi and often avoids the limit or branch flip that blocked the first solution.
        try:
            return _plan(cell, [_turned_half(w) for w in waypoints])
        except ExpertFailure as second_failure:
            raise ExpertFailure(f"{first_failure}; turned half a turn: {second_failure}") from None


HALF_TURN = np.diag([-1.0, -1.0, 1.0])


def _turned_half(waypoint: Waypoint) -> Waypoint:
    return Waypoint(waypoint.position, waypoint.rotation @ HALF_TURN, waypoint.gripper, waypoint.speed,
                    waypoint.min_duration)


def _plan(cell: SimCell, waypoints: list[Waypoint]) -> ExpertPlan:
    object_pose = cell.object_pose()
    first, *contact = waypoints
    start_pose = _world_pose(object_pose, first)
    poses, durations, gripper = _densify(start_pose, contact, object_pose)
    q_now = cell.arm_positions()
    path = _collision_free_path(cell, q_now, np.concatenate([start_pose[None], poses]))
    limits = cell.config.description.limits
    timing = TimingSettings(velocity_scale=VELOCITY_FRACTION, acceleration_scale=ACCELERATION_FRACTION)
    approach = retime_segments(np.stack([q_now, path[0]]), limits, timing)  # toppra, rest to rest
    approach_q, approach_t = approach.positions[1:], approach.times[1:]
    joint_time = (np.abs(np.diff(path, axis=0)) / (limits.velocity * VELOCITY_FRACTION)).max(axis=1)
    positions = np.vstack([approach_q, path[1:]])
    steps = np.concatenate([np.diff(approach.times), np.maximum(durations, joint_time)])
    steps = _within_acceleration(np.vstack([q_now, positions]), steps, limits.acceleration * ACCELERATION_FRACTION)
    approach_gripper = np.full(len(approach_t), first.gripper)
    return ExpertPlan(names=cell.config.description.joint_names, positions=positions, times=np.cumsum(steps),
                      gripper=np.concatenate([approach_gripper, gripper]),
                      tool_poses=np.concatenate([np.repeat(start_pose[None], len(approach_t), 0), poses]))


def _collision_free_path(cell: SimCell, q_now: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Joint path along `poses` whose approach from `q_now` and itself are free of self- and table collision.

    The planner's IK gives one continuous branch per IK solution of the first pose (the one nearest the current
    arm first); the first branch the planner's collision world finds free is taken, so the safety layer's
    collision check passes.
    """
    variant = cell.config.description.variant
    solver, world = ik_solver(variant), _collision_world(variant)
    collisions = []
    for branch in solver.trajectory_branches(poses, seed=q_now):
        if isinstance(branch, TrajectoryIkResult):  # no branch at all: the reason why
            raise ExpertFailure(f"{_label(cell)}: {branch.message}")
        hit = world.first_invalid(np.vstack([q_now, branch]), max_step=COLLISION_STEP)
        if hit is None:
            return branch
        collisions.append(f"waypoint {hit[0]}: {world.describe(hit[1])}")
    raise ExpertFailure(f"{_label(cell)}: every IK branch collides ({'; '.join(dict.fromkeys(collisions))})")


@lru_cache(maxsize=4)
def _collision_world(variant: str) -> CollisionWorld:
    return CollisionWorld(_franka_model(variant), boxes=(default_table(),))


def _within_acceleration(path: np.ndarray, steps: np.ndarray, limit: np.ndarray, rounds: int = 1000
                         ) -> np.ndarray:
    """Stretch the time steps around every waypoint whose finite-difference acceleration exceeds `limit`.

    The tool speeds of the waypoints set the timing; where a speed change is too abrupt for the joints, the
    steps on both sides of it grow by 10 % until the safety layer's acceleration check would pass.
    """
    steps = steps.copy()
    for _ in range(rounds):
        velocity = np.diff(path, axis=0) / steps[:, None]
        acceleration = np.diff(velocity, axis=0) / (0.5 * (steps[:-1] + steps[1:]))[:, None]
        over = np.flatnonzero((np.abs(acceleration) > limit).any(axis=1))
        if over.size == 0:
            return steps
        steps[over] *= 1.1
        steps[over + 1] *= 1.1
    raise ExpertFailure("could not time the expert's path within the acceleration limits")


def _label(cell: SimCell) -> str:
    return f"{cell.task.name} seed {cell.sample.seed if cell.sample else '?'}"


def _world_pose(object_pose: np.ndarray, waypoint: Waypoint) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = object_pose[:3, :3] @ waypoint.rotation
    pose[:3, 3] = object_pose[:3, :3] @ waypoint.position + object_pose[:3, 3]
    return pose


def run_expert(cell: SimCell, settle: float = 0.5, on_step=None) -> bool:
    """Plan and execute the expert in the current scene; True when the task's success check holds after."""
    plan = plan_expert(cell)
    cell.run_trajectory(checked_plan(cell, plan), settle=settle, on_step=on_step)
    return cell.task_status().success


def checked_plan(cell: SimCell, plan: ExpertPlan) -> CheckedTrajectory:
    """The plan through the cell's safety checks; a rejection is an ExpertFailure naming the violation."""
    try:
        return cell.check(plan.names, plan.positions, plan.times, plan.gripper)
    except TrajectoryRejected as exc:
        raise ExpertFailure(f"{_label(cell)}: the safety layer rejects the expert's trajectory: {exc}") from None
