"""Planner benchmark: IK per pose, feasibility per candidate in cluttered rendered scenes, the 16-candidate worst
case, and a dense independent recheck of every path over random planning problems.

Scenes: the sim cell's Franka (kalm_cell.sim.franka, the planner's own description) on a 1.3 x 1.6 m table with
8 random boxes and cylinders, seen by a 640x480 depth camera at a random pose in front of the robot, rendered
offscreen with MuJoCo (the robot is in the image at its start state, as on a real cell).

    MUJOCO_GL=osmesa python -m benchmarks.planner_bench [--scenes 10] [--problems 200] [--seed 0]

Prints one line per figure; `--json PATH` also writes them.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass

import mujoco
import numpy as np
from tqdm import tqdm

from kalm_cell.sim.camera import RgbdRenderer, camera_extrinsics, camera_intrinsics, look_at, optical_to_mujoco_quat
from kalm_cell.sim.franka import arm_qpos_addresses, franka_spec
from kalm_planner.collision import CollisionWorld, interpolate
from kalm_planner.description import READY_POSE, FrankaDescription, load_franka
from kalm_planner.feasibility import TABLE_CENTER, TABLE_SIZE, FeasibilityChecker, FeasibilitySettings, Reason
from kalm_planner.ik import IkSolver
from kalm_planner.planning import PlanStatus, plan_joint_path
from kalm_planner.scene import SceneSettings
from kalm_planner.timing import retime_segments

WIDTH, HEIGHT = 640, 480
CAMERA = "bench_camera"
START_CLEARANCE = 0.05  # m between the robot at its start state and every object (MuJoCo ground truth)


@dataclass
class Clutter:
    kind: str  # "box" or "cylinder"
    center: np.ndarray  # (3,) base frame, metres
    half: np.ndarray  # box half sizes, or (radius, radius, half height)

    @property
    def top(self) -> np.ndarray:
        return self.center + [0.0, 0.0, self.half[2]]


@dataclass
class Scene:
    model: mujoco.MjModel
    data: mujoco.MjData
    clutter: list[Clutter]


def random_clutter(rng: np.random.Generator, count: int = 8) -> list[Clutter]:
    items: list[Clutter] = []
    while len(items) < count:
        xy = rng.uniform([0.3, -0.45], [0.75, 0.45])
        if np.linalg.norm(xy) < 0.32 or any(np.linalg.norm(xy - i.center[:2]) < 0.13 for i in items):
            continue
        half_height = rng.uniform(0.02, 0.12)
        kind = "box" if rng.random() < 0.6 else "cylinder"
        half = (np.r_[rng.uniform(0.02, 0.06, 2), half_height] if kind == "box"
                else np.r_[np.full(2, rng.uniform(0.02, 0.05)), half_height])
        items.append(Clutter(kind, np.r_[xy, half_height], half))
    return items


def _geom_xml(index: int, item: Clutter) -> str:
    size = item.half if item.kind == "box" else item.half[[0, 2]]  # a MuJoCo cylinder is (radius, half height)
    return (f'<geom name="clutter{index}" type="{item.kind}" pos="{" ".join(map(str, item.center))}" '
            f'size="{" ".join(map(str, size))}" rgba="0.7 0.4 0.2 1"/>')


def build_scene(rng: np.random.Generator) -> Scene:
    clutter = random_clutter(rng)
    half = np.array(TABLE_SIZE) / 2
    geoms = "\n".join(_geom_xml(i, c) for i, c in enumerate(clutter))
    xml = f"""
<mujoco model="planner_bench">
  <visual><global offwidth="{WIDTH}" offheight="{HEIGHT}"/><quality shadowsize="0" offsamples="0"/>
    <map znear="0.01" zfar="50"/></visual>
  <worldbody>
    <light directional="true" pos="1 -1 2" dir="-0.4 0.4 -1" castshadow="false"/>
    <geom name="table" type="box" size="{half[0]} {half[1]} {half[2]}"
          pos="{TABLE_CENTER[0]} {TABLE_CENTER[1]} {TABLE_CENTER[2]}" group="1"/>
    <camera name="{CAMERA}" pos="1.5 0 1" fovy="42.5"/>
    {geoms}
  </worldbody>
</mujoco>"""
    spec = mujoco.MjSpec.from_string(xml)
    spec.attach(franka_spec(FrankaDescription()), frame=spec.worldbody.add_frame(pos=[0, 0, 0]), prefix="")
    model = spec.compile()
    # camera in front of the robot: elevation 30-60 deg, azimuth +-60 deg, 1.2-1.6 m from the table centre
    elevation, azimuth = np.radians(rng.uniform(30, 60)), np.radians(rng.uniform(-60, 60))
    distance = rng.uniform(1.2, 1.6)
    target = np.array([0.5, 0.0, 0.05])
    position = target + distance * np.array([np.cos(elevation) * np.cos(azimuth),
                                             np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    camera = model.camera(CAMERA).id
    model.cam_pos[camera] = position
    model.cam_quat[camera] = optical_to_mujoco_quat(look_at(position, target, np.array([0.0, 1.0, 0.0])))
    return Scene(model, mujoco.MjData(model), clutter)


def render(scene: Scene, renderer: RgbdRenderer, q: np.ndarray):
    scene.data.qpos[:] = 0.0
    scene.data.qpos[arm_qpos_addresses(scene.model)] = q
    mujoco.mj_forward(scene.model, scene.data)
    camera = scene.model.camera(CAMERA).id
    _, depth = renderer.render(scene.data, camera)
    return depth, camera_intrinsics(scene.model, camera, WIDTH, HEIGHT), camera_extrinsics(scene.model,
                                                                                          scene.data, camera)


def press_candidate(rng: np.random.Generator, item: Clutter, tilt_max: float = 0.0):
    """48 tool poses from 15 cm above the object's top down to 2 cm above it, random yaw and tilt."""
    from scipy.spatial.transform import Rotation

    yaw, tilt = rng.uniform(-np.pi, np.pi), rng.uniform(0.0, tilt_max)
    rotation = (Rotation.from_euler("z", yaw) * Rotation.from_euler("y", tilt)).as_matrix() @ np.diag([1, -1, -1])
    approach_axis = rotation[:, 2]
    poses = np.tile(np.eye(4), (48, 1, 1))
    poses[:, :3, :3] = rotation
    poses[:, :3, 3] = item.top - np.linspace(0.15, 0.02, 48)[:, None] * approach_axis
    return type("Candidate", (), {"poses": poses, "gripper": np.ones(48)})()


class Timings(list):
    """(wall, process CPU) seconds of each measured block. The CPU time is what the block cost this process: on
    the shared 2-core machine the wall time also holds the other processes' share."""

    @contextlib.contextmanager
    def measure(self) -> Iterator[None]:
        wall, cpu = time.perf_counter(), time.process_time()
        yield
        self.append((time.perf_counter() - wall, time.process_time() - cpu))

    def summary(self) -> str:
        if not self:
            return "n=0"
        wall, cpu = (np.array(column) * 1e3 for column in zip(*self, strict=True))
        return (f"median {np.median(wall):.1f} ms (CPU {np.median(cpu):.1f}), p90 {np.percentile(wall, 90):.1f} ms "
                f"(CPU {np.percentile(cpu, 90):.1f}), max {wall.max():.1f} ms (CPU {cpu.max():.1f}), n={len(self)}")


def bench_ik(franka, rng: np.random.Generator, count: int) -> dict:
    solver = IkSolver(franka)
    limits = franka.description.limits
    cold, tracked, successes = Timings(), Timings(), 0
    for q in tqdm(rng.uniform(limits.lower, limits.upper, size=(count, 7)), desc="IK", leave=False):
        target = franka.tool_pose(q)
        with cold.measure():
            result = solver.solve(target, seed=READY_POSE)
        successes += result.success
        nearby = franka.tool_pose(q + rng.normal(0.0, 0.01, 7))  # the next pose of a trajectory
        with tracked.measure():
            solver.solve_from(nearby, q)
    return {"ik_cold": cold, "ik_tracking": tracked, "ik_success_rate": successes / count}


def bench_candidates(franka, scenes: list[Scene], rng: np.random.Generator, settings: FeasibilitySettings) -> dict:
    # every candidate of a request is checked, however long it takes: the budget would hide the worst case
    checker = FeasibilityChecker(franka, dataclasses.replace(settings, request_time_limit=60.0))
    scene_t, one_t, feasible_t, all16_t, first16_t = Timings(), Timings(), Timings(), Timings(), Timings()
    reasons = []
    for scene in tqdm(scenes, desc="scenes", leave=False):
        with RgbdRenderer(scene.model, WIDTH, HEIGHT) as renderer:
            depth, intrinsics, camera_pose = render(scene, renderer, READY_POSE)
        for item in scene.clutter:
            with scene_t.measure():
                points = checker.scene_points(depth, intrinsics, camera_pose, READY_POSE, item.top[None])
            for _ in range(2):
                candidate = press_candidate(rng, item, tilt_max=np.radians(40))
                with one_t.measure():
                    result = checker.check([candidate], READY_POSE, points)
                reasons.append(result.verdicts[0].reason)
                if result.success:
                    feasible_t.append(one_t[-1])
        # 16 candidates around one object, every one fully checked (the worst case for a request)
        item = scene.clutter[int(rng.integers(len(scene.clutter)))]
        points = checker.scene_points(depth, intrinsics, camera_pose, READY_POSE, item.top[None])
        candidates = [press_candidate(rng, item, tilt_max=np.radians(60)) for _ in range(16)]
        with all16_t.measure():
            checker.check(candidates, READY_POSE, points, check_all=True)
        with first16_t.measure():
            checker.check(candidates, READY_POSE, points)
    counts = {reason.name: int(sum(r == reason for r in reasons)) for reason in Reason}
    return {"scene_points": scene_t, "candidate": one_t, "feasible_candidate": feasible_t, "all16_checked": all16_t,
            "first_feasible_of16": first16_t, "reasons": counts}


def bench_unreachable16(franka, settings: FeasibilitySettings) -> Timings:
    checker = FeasibilityChecker(franka, settings)
    # inside the reach bound, so every candidate runs IK from all seeds before it is rejected
    far = type("Candidate", (), {"poses": np.tile(np.eye(4), (48, 1, 1)), "gripper": np.ones(48)})()
    far.poses[:, :3, :3] = np.diag([1, -1, -1])
    far.poses[:, :3, 3] = [0.0, 0.0, 1.19]
    timings = Timings()
    with timings.measure():
        checker.check([far] * 16, READY_POSE)
    return timings


class GroundTruth:
    """MuJoCo's own collision detection on the simulated scene (STL meshes, the objects' full volume, including
    the parts the depth camera cannot see): is the robot touching the table or any object?"""

    def __init__(self, scene: Scene):
        self.model, self.data = scene.model, mujoco.MjData(scene.model)
        self.arm = arm_qpos_addresses(scene.model)
        self.fingers = np.array([self.model.jnt_qposadr[self.model.joint(f"panda_finger_joint{i}").id]
                                 for i in (1, 2)])
        bodies = [self.model.body(self.model.geom_bodyid[g]).name for g in range(self.model.ngeom)]
        self.robot_geom = np.array([name.startswith("panda_") for name in bodies])

    def clearance(self, q: np.ndarray, limit: float = 0.2) -> float:
        """Smallest distance (m) between the robot and the table or any object, up to `limit`."""
        self._pose(q)
        collides = (self.model.geom_contype != 0) | (self.model.geom_conaffinity != 0)
        moving = self.model.body_weldid[self.model.geom_bodyid] != 0  # panda_link0 is welded to the table's world
        robot = np.flatnonzero(self.robot_geom & collides & moving)
        environment = np.flatnonzero(~self.robot_geom & collides)
        return min(mujoco.mj_geomDistance(self.model, self.data, int(a), int(b), limit, None)
                   for a in robot for b in environment)

    def _pose(self, q: np.ndarray) -> None:
        self.data.qpos[:] = 0.0
        self.data.qpos[self.arm] = q
        self.data.qpos[self.fingers] = 0.04  # open, as the planner's model
        mujoco.mj_kinematics(self.model, self.data)

    def contacts(self, q: np.ndarray) -> int:
        self._pose(q)
        mujoco.mj_collision(self.model, self.data)
        count = 0
        for contact in self.data.contact[:self.data.ncon]:
            robot = self.robot_geom[contact.geom1], self.robot_geom[contact.geom2]
            if robot[0] != robot[1] and contact.dist < 0:
                count += 1
        return count


def bench_recheck(franka, scenes: list[Scene], rng: np.random.Generator, problems: int,
                  settings: FeasibilitySettings) -> dict:
    """Random start/goal pairs in the cluttered scenes, each start at least START_CLEARANCE from every object in
    the ground truth (a robot at rest does not touch an object the camera cannot see). Every returned path and its
    time-parameterised samples are rechecked every 0.002 rad with no padding: MuJoCo's ground-truth contacts of
    the robot with the table and the objects, and Pinocchio's STL mesh model of the robot against itself (SRDF
    pairs) and the table."""
    checker = FeasibilityChecker(franka, settings)
    meshes = load_franka(FrankaDescription(collision_geometry="meshes"))
    mesh_world = CollisionWorld(meshes, checker.settings.boxes)
    solver = IkSolver(franka)
    truths = [GroundTruth(scene) for scene in scenes]
    stats = {"problems": 0, "solved": 0, "used_rrt": 0, "timeouts": 0, "other": 0, "checked_configurations": 0,
             "ground_truth_collisions": 0, "mesh_model_collisions": 0, "plan": Timings()}
    progress = tqdm(total=problems, desc="planning problems", leave=False)
    attempt = 0
    while stats["problems"] < problems:
        scene, truth = scenes[attempt % len(scenes)], truths[attempt % len(scenes)]
        attempt += 1
        start_pose, goal_pose = (press_candidate(rng, scene.clutter[int(rng.integers(8))], np.radians(45)).poses[0]
                                 for _ in range(2))
        start, goal = solver.solve(start_pose, READY_POSE), solver.solve(goal_pose, READY_POSE)
        if not (start.success and goal.success) or truth.clearance(start.q) < START_CLEARANCE:
            continue  # a real start state is at rest in free space, not touching an object it cannot see
        with RgbdRenderer(scene.model, WIDTH, HEIGHT) as renderer:
            depth, intrinsics, camera_pose = render(scene, renderer, start.q)
        world, _ = checker.worlds(checker.scene_points(depth, intrinsics, camera_pose, start.q))
        if not (world.is_valid(start.q) and world.is_valid(goal.q)):
            continue
        stats["problems"] += 1
        progress.update()
        with stats["plan"].measure():
            result = plan_joint_path(world, start.q, goal.q, checker.settings.planner, time_limit=1.0)
        if result.status != PlanStatus.SOLVED:
            stats["timeouts" if result.status == PlanStatus.TIMEOUT else "other"] += 1
            continue
        stats["solved"] += 1
        stats["used_rrt"] += result.used_rrt
        timed = retime_segments(result.path, franka.description.limits, checker.settings.timing)
        configurations = np.concatenate([interpolate(result.path, 0.002)[0], interpolate(timed.positions, 0.002)[0]])
        stats["checked_configurations"] += len(configurations)
        stats["ground_truth_collisions"] += any(truth.contacts(q) for q in configurations)
        stats["mesh_model_collisions"] += mesh_world.first_invalid(result.path, 0.002) is not None
    progress.close()
    return stats


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--problems", type=int, default=200)
    parser.add_argument("--ik-poses", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--robot-shadow-depth", type=float, default=SceneSettings().robot_shadow_depth,
                        help="metres behind the arm counted as occupied (kalm_planner.scene.SceneSettings)")
    parser.add_argument("--json", help="also write the figures to this file")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    franka = load_franka()
    scenes = [build_scene(rng) for _ in range(args.scenes)]
    figures: dict = {}
    figures.update(bench_ik(franka, rng, args.ik_poses))
    settings = FeasibilitySettings(scene=SceneSettings(robot_shadow_depth=args.robot_shadow_depth))
    figures.update(bench_candidates(franka, scenes, rng, settings))
    figures["unreachable16"] = bench_unreachable16(franka, settings)
    figures["recheck"] = bench_recheck(franka, scenes, rng, args.problems, settings)
    recheck = figures["recheck"]
    print(f"IK per pose, cold (seeds: rest posture + 8 random): {figures['ik_cold'].summary()}, "
          f"success {figures['ik_success_rate']:.1%}")
    print(f"IK per pose, tracking the previous pose: {figures['ik_tracking'].summary()}")
    print(f"scene from depth (640x480, per request): {figures['scene_points'].summary()}")
    print(f"feasibility of one candidate: {figures['candidate'].summary()}; reasons {figures['reasons']}")
    print(f"feasibility of one feasible candidate: {figures['feasible_candidate'].summary()}")
    print(f"16 candidates, all fully checked: {figures['all16_checked'].summary()}")
    print(f"16 candidates, stop at the first feasible: {figures['first_feasible_of16'].summary()}")
    print(f"16 unreachable candidates (IK from every seed): {figures['unreachable16'].summary()}")
    print(f"planning problems: {recheck['problems']}, solved {recheck['solved']} (RRT {recheck['used_rrt']}), "
          f"timeouts {recheck['timeouts']}, other {recheck['other']}; planning {recheck['plan'].summary()}")
    print(f"dense independent recheck of every solved path, 0.002 rad, no padding "
          f"({recheck['checked_configurations']} configurations): paths touching the table/objects in MuJoCo "
          f"{recheck['ground_truth_collisions']}, paths in collision with the STL mesh model "
          f"{recheck['mesh_model_collisions']}")
    if args.json:
        with open(args.json, "w") as stream:
            json.dump(figures, stream, indent=1, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
