"""`kalm record`: scripted-expert demonstrations in the sim cell, one rosbag2 (MCAP) per demo.

    kalm record --task drawer-open --demos 10 --out demos/drawer-open/

Each demo is one randomised scene (seed = --first-seed, then upwards) executed by the task's scripted expert.
A seed whose expert fails (no IK, or the success check never held) is skipped and the next seed is used. A bag
is written under `<out>/.partial/<name>/` and moved to `<out>/<name>/` only when complete, so an interrupted
recording leaves no half bag among the demos (a leftover `.partial` folder is cleared on the next run). With
--overwrite an existing bag of the same seed is replaced only then: it is moved aside to `<out>/.previous/<name>/`,
the new bag moved in, and the old one deleted (a run interrupted between the two moves puts it back next time);
a recording that fails or is interrupted leaves the old bag as it was.

Topics (the names the real cell's drivers use, so the same readers work on both):
- /camera/camera/color/image_raw (rgb8), /camera/camera/aligned_depth_to_color/image_raw (16UC1 mm), both
  camera_info topics, at --rate Hz (simulation time), the first frame before the arm moves;
- /camera/camera/pose (PoseStamped, colour optical frame in `base`) with every frame, and once on /tf_static the
  same pose as the sim bridge's tree (base -> camera_link -> ... -> camera_color_optical_frame, realsense2_camera's
  names: kalm_msgs_py.frames.camera_transforms);
- /joint_states, /franka_robot_state_broadcaster/current_pose (tool frame), /kalm/demo/gripper (commanded
  opening, std_msgs/Float32, 0 closed .. 1 open) at --joint-rate Hz; /kalm/task (std_msgs/String, task text);
- evaluation only: /kalm/sim/task_state, /kalm/sim/object_pose, /kalm/sim/keypoints at 10 Hz.
Messages are built with kalm_msgs_py (rclpy types; tf2_msgs is built in ros2_ws where the distribution lacks it)
and written with rosbags' serialiser (kalm_msgs_py.bags.serialize_for_bag).
"""

from __future__ import annotations

import argparse
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kalm_runtime.errors import CliError

BASE_FRAME = "base"
CAMERA_FRAME = "camera_color_optical_frame"  # kalm_runtime.graph_names.CAMERA_COLOR_OPTICAL_FRAME
COLOR = "/camera/camera/color/image_raw"
COLOR_INFO = "/camera/camera/color/camera_info"
DEPTH = "/camera/camera/aligned_depth_to_color/image_raw"
DEPTH_INFO = "/camera/camera/aligned_depth_to_color/camera_info"
CAMERA_POSE = "/camera/camera/pose"
TF_STATIC = "/tf_static"
JOINT_STATES = "/joint_states"
TOOL_POSE = "/franka_robot_state_broadcaster/current_pose"
GRIPPER = "/kalm/demo/gripper"
TASK_TEXT = "/kalm/task"
TASK_STATE = "/kalm/sim/task_state"
OBJECT_POSE = "/kalm/sim/object_pose"
KEYPOINTS = "/kalm/sim/keypoints"
STATE_RATE = 10.0  # Hz of the ground-truth topics
PARTIAL, PREVIOUS = ".partial", ".previous"  # under --out: bags being written, old bags being replaced


@dataclass(frozen=True)
class RecordSettings:
    task: str
    demos: int
    out: Path
    first_seed: int = 0
    rate: float = 10.0  # Hz of colour + depth frames
    joint_rate: float = 50.0  # Hz of joint states, tool pose and gripper
    max_attempts: int = 0  # seeds tried at most; 0 = 3 x demos
    overwrite: bool = False
    randomize_camera: bool = True
    randomize_object: bool = True
    camera_distance: tuple[float, float] = (1.5, 2.0)  # m; the paper's Meta-World range by default


@dataclass(frozen=True)
class DemoResult:
    seed: int
    path: Path | None  # None when the expert failed and no bag was kept
    frames: int
    duration: float  # s of simulation
    reason: str = ""


def _qos(reliable: bool, depth: int, transient_local: bool = False) -> Any:
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    zero = QosTime(sec=0, nsec=0)
    return Qos(history=QosHistory.KEEP_LAST, depth=depth,
               reliability=QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
               durability=QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
               deadline=zero, lifespan=zero, liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=zero,
               avoid_ros_namespace_conventions=False)


# topic -> (message type, reliable, depth, transient local): the camera topics as realsense2_camera offers them
# (SYSTEM_DEFAULT: reliable under Fast DDS; kalm_runtime.qos), the tool pose best effort as franka_ros2 publishes it.
TOPIC_TYPES: dict[str, tuple[str, bool, int, bool]] = {
    COLOR: ("sensor_msgs/msg/Image", True, 2, False),
    COLOR_INFO: ("sensor_msgs/msg/CameraInfo", True, 2, False),
    DEPTH: ("sensor_msgs/msg/Image", True, 2, False),
    DEPTH_INFO: ("sensor_msgs/msg/CameraInfo", True, 2, False),
    CAMERA_POSE: ("geometry_msgs/msg/PoseStamped", True, 1, True),
    TF_STATIC: ("tf2_msgs/msg/TFMessage", True, 1, True),
    JOINT_STATES: ("sensor_msgs/msg/JointState", True, 10, False),
    TOOL_POSE: ("geometry_msgs/msg/PoseStamped", False, 5, False),
    GRIPPER: ("std_msgs/msg/Float32", True, 10, False),
    TASK_TEXT: ("std_msgs/msg/String", True, 1, True),
    TASK_STATE: ("kalm_msgs/msg/TaskState", True, 10, False),
    OBJECT_POSE: ("geometry_msgs/msg/PoseStamped", True, 10, False),
    KEYPOINTS: ("kalm_msgs/msg/KeypointSet", True, 10, False),
}


class DemoBagWriter:
    """One MCAP rosbag2 with the demo topics; `write` takes rclpy messages."""

    def __init__(self, path: Path):
        from rosbags.rosbag2 import StoragePlugin, Writer

        from kalm_msgs_py.bags import typestore

        self.path = path
        self.typestore = typestore()
        self._writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._connections = {
            topic: self._writer.add_connection(topic, msgtype, typestore=self.typestore,
                                               offered_qos_profiles=[_qos(reliable, depth, latched)])
            for topic, (msgtype, reliable, depth, latched) in TOPIC_TYPES.items()}

    def write(self, topic: str, message: Any, stamp_ns: int) -> None:
        from kalm_msgs_py.bags import serialize_for_bag

        self._writer.write(self._connections[topic], stamp_ns, serialize_for_bag(message))

    def close(self) -> None:
        self._writer.close()

    def abort(self) -> None:
        self._writer.abort()


class DemoRecorder:
    """Writes what the cell shows while the expert works: frames, joints, tool, gripper, ground truth."""

    def __init__(self, writer: DemoBagWriter, cell: Any, plan: Any, start_ns: int, settings: RecordSettings):
        from kalm_msgs_py.camera import Intrinsics

        self.writer, self.cell, self.plan, self.start_ns = writer, cell, plan, start_ns
        self.joint_names = [*cell.config.description.joint_names, *_finger_names(cell)]
        self.frame_period, self.joint_period = 1.0 / settings.rate, 1.0 / settings.joint_rate
        self.next_frame = self.next_joint = self.next_state = 0.0
        self.frames = 0
        k = cell.intrinsics("scene")
        self.intrinsics = Intrinsics(k.width, k.height, k.fx, k.fy, k.cx, k.cy)
        self.plan_start = cell.time  # the trajectory starts now; plan times count from here

    def stamp(self, seconds: float) -> tuple[int, float]:
        nanoseconds = self.start_ns + int(round(seconds * 1e9))
        return nanoseconds, nanoseconds * 1e-9

    def write_once(self) -> None:
        from std_msgs.msg import String

        from kalm_msgs_py.frames import CameraFrames, camera_transforms
        from kalm_msgs_py.tf import transforms_to_tf_message

        ns, seconds = self.stamp(0.0)
        self.writer.write(TASK_TEXT, String(data=self.cell.task.text), ns)
        tree = camera_transforms(self.cell.extrinsics("scene"), BASE_FRAME, CameraFrames.of_color_optical(CAMERA_FRAME),
                                 seconds)
        self.writer.write(TF_STATIC, transforms_to_tf_message(tree), ns)

    def __call__(self, cell: Any) -> None:
        now = cell.time
        if now + 1e-9 >= self.next_joint:
            self._write_joints(now)
            self.next_joint += self.joint_period
        if now + 1e-9 >= self.next_frame:
            self._write_frame(now)
            self.next_frame += self.frame_period
        if now + 1e-9 >= self.next_state:
            self._write_truth(now)
            self.next_state += 1.0 / STATE_RATE

    def _write_frame(self, now: float) -> None:
        from kalm_msgs_py.camera import intrinsics_to_camera_info
        from kalm_msgs_py.image import array_to_image, metres_to_depth_image

        frame = self.cell.render("scene")
        ns, stamp = self.stamp(now)
        info = intrinsics_to_camera_info(self.intrinsics, CAMERA_FRAME, stamp)
        self.writer.write(COLOR, array_to_image(frame.rgb, "rgb8", CAMERA_FRAME, stamp), ns)
        self.writer.write(DEPTH, metres_to_depth_image(frame.depth, "16UC1", CAMERA_FRAME, stamp), ns)
        self.writer.write(COLOR_INFO, info, ns)
        self.writer.write(DEPTH_INFO, info, ns)
        self.writer.write(CAMERA_POSE, _pose_stamped(frame.extrinsics, stamp), ns)
        self.frames += 1

    def _write_joints(self, now: float) -> None:
        from std_msgs.msg import Float32

        from kalm_msgs_py.joints import data_to_joint_state

        cell = self.cell
        ns, stamp = self.stamp(now)
        position = np.concatenate([cell.arm_positions(), cell.finger_positions()])
        velocity = np.concatenate([cell.arm_velocities(), np.zeros(2)])
        effort = np.concatenate([cell.arm_efforts(), np.zeros(2)])
        self.writer.write(JOINT_STATES, data_to_joint_state(self.joint_names, position, velocity, effort, stamp),
                          ns)
        self.writer.write(TOOL_POSE, _pose_stamped(cell.tool_pose(), stamp), ns)
        command = float(np.interp(now - self.plan_start, self.plan.times, self.plan.gripper,
                                  left=self.plan.gripper[0], right=self.plan.gripper[-1]))
        self.writer.write(GRIPPER, Float32(data=command), ns)

    def _write_truth(self, now: float) -> None:
        from kalm_msgs.msg import TaskState
        from kalm_msgs_py.kalm_types import Keypoint, KeypointSet, keypoint_set_to_msg
        from kalm_msgs_py.stamps import make_header

        cell = self.cell
        ns, stamp = self.stamp(now)
        status = cell.task_status()
        self.writer.write(TASK_STATE, TaskState(header=make_header(BASE_FRAME, stamp), task=cell.task.name,
                                                seed=cell.sample.seed, success=status.success,
                                                progress=status.progress, quantity=status.quantity,
                                                summary=status.summary), ns)
        self.writer.write(OBJECT_POSE, _pose_stamped(cell.object_pose(), stamp), ns)
        keypoints = [Keypoint(id=i, position=p) for i, p in enumerate(cell.keypoints().values())]
        self.writer.write(KEYPOINTS, keypoint_set_to_msg(KeypointSet(skill=cell.task.name, keypoints=keypoints,
                                                                     frame_id=BASE_FRAME,
                                                                     camera_frame=CAMERA_FRAME, stamp=stamp)), ns)


def _finger_names(cell: Any) -> list[str]:
    variant = cell.config.description.variant
    return [f"{variant}_finger_joint1", f"{variant}_finger_joint2"]


def _pose_stamped(matrix: np.ndarray, stamp: float) -> Any:
    from geometry_msgs.msg import PoseStamped

    from kalm_msgs_py.poses import matrix_to_pose
    from kalm_msgs_py.stamps import make_header

    return PoseStamped(header=make_header(BASE_FRAME, stamp), pose=matrix_to_pose(matrix))


def record_demo(cell: Any, seed: int, partial: Path, settings: RecordSettings) -> DemoResult:
    """Reset to `seed`, run the expert while writing `partial`; the bag is kept only on success."""
    from kalm_cell.sim.experts import ExpertFailure, checked_plan, plan_expert

    cell.reset(seed)
    try:
        plan = plan_expert(cell)
    except ExpertFailure as exc:
        return DemoResult(seed, None, 0, 0.0, f"expert has no plan: {exc}")
    writer = DemoBagWriter(partial)
    try:
        recorder = DemoRecorder(writer, cell, plan, time.time_ns(), settings)
        recorder.write_once()
        recorder(cell)  # the scene before anything moves: the demo's first frame
        checked = checked_plan(cell, plan)
        cell.run_trajectory(checked, settle=0.5, on_step=recorder)
    except BaseException:
        writer.abort()
        shutil.rmtree(partial, ignore_errors=True)
        raise
    writer.close()
    if not cell.task_status().success:
        shutil.rmtree(partial, ignore_errors=True)
        return DemoResult(seed, None, recorder.frames, cell.time, f"task not achieved ({cell.task_status()})")
    return DemoResult(seed, partial, recorder.frames, cell.time)


def replace_demo(new: Path, final: Path) -> None:
    """Move the complete bag `new` to `final`; a bag already there is moved aside first and deleted only once the
    new one is in place."""
    aside = final.parent / PREVIOUS / final.name
    if final.exists():
        aside.parent.mkdir(exist_ok=True)
        shutil.rmtree(aside, ignore_errors=True)
        final.rename(aside)
    new.rename(final)
    shutil.rmtree(aside, ignore_errors=True)


def restore_replaced(out: Path) -> None:
    """Put back an old bag whose replacement never arrived (a run stopped between the moves of `replace_demo`)."""
    for aside in sorted((out / PREVIOUS).glob("*")):
        if (out / aside.name).exists():
            shutil.rmtree(aside)
        else:
            aside.rename(out / aside.name)
    if (out / PREVIOUS).is_dir():
        (out / PREVIOUS).rmdir()


def record(settings: RecordSettings, progress: bool = True) -> list[DemoResult]:
    """Record `settings.demos` successful demos; returns every attempt (kept ones have a path)."""
    from tqdm import tqdm

    from kalm_cell.sim.cell import CellConfig, SimCell
    from kalm_cell.sim.randomization import RandomizationConfig

    out = settings.out
    out.mkdir(parents=True, exist_ok=True)
    staging = out / PARTIAL
    shutil.rmtree(staging, ignore_errors=True)  # leftovers of an interrupted run: never bags
    restore_replaced(out)
    staging.mkdir()
    randomization = RandomizationConfig(object_pose=settings.randomize_object, camera_pose=settings.randomize_camera,
                                        distance_range=settings.camera_distance)
    cell = SimCell(settings.task, CellConfig(randomization=randomization))
    attempts = settings.max_attempts or 3 * settings.demos
    results: list[DemoResult] = []
    kept = 0
    bar = tqdm(total=settings.demos, desc=f"recording {settings.task}", unit="demo", disable=not progress)
    try:
        for seed in range(settings.first_seed, settings.first_seed + attempts):
            if kept == settings.demos:
                break
            name = f"{settings.task}_seed{seed:04d}"
            final = out / name
            if final.exists() and not settings.overwrite:
                raise CliError(f"{final} already exists (use --overwrite, another --out or --first-seed)")
            result = record_demo(cell, seed, staging / name, settings)
            if result.path is not None:
                replace_demo(result.path, final)
                result = DemoResult(seed, final, result.frames, result.duration)
                kept += 1
                bar.update()
            results.append(result)
    finally:
        bar.close()
        cell.close()
        shutil.rmtree(staging, ignore_errors=True)
        restore_replaced(out)
    return results


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from kalm_cell.sim.tasks import TASKS

    parser.add_argument("--task", required=True, choices=list(TASKS), help="the sim task to demonstrate")
    parser.add_argument("--demos", type=int, default=10, help="successful demos to record (default 10)")
    parser.add_argument("--out", required=True, type=Path, help="folder for the bags, e.g. demos/drawer-open/")
    parser.add_argument("--first-seed", type=int, default=0, help="first scene seed (default 0)")
    parser.add_argument("--rate", type=float, default=10.0, help="colour + depth frames per second (default 10)")
    parser.add_argument("--joint-rate", type=float, default=50.0,
                        help="joint states, tool poses and gripper commands per second (default 50)")
    parser.add_argument("--max-attempts", type=int, default=0, help="seeds to try at most (default 3 x demos)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace bags of the same seeds in --out (each once its new recording is complete)")
    parser.add_argument("--fixed-camera", action="store_true", help="do not randomise the scene camera")
    parser.add_argument("--camera-distance", type=float, nargs=2, default=(1.5, 2.0), metavar=("MIN", "MAX"),
                        help="scene camera distance range in m (default 1.5 2.0, the paper's)")
    parser.add_argument("--fixed-object", action="store_true", help="do not randomise the object pose")


def run(args: argparse.Namespace) -> int:
    if args.demos <= 0:
        raise CliError(f"--demos must be > 0, got {args.demos}")
    if args.rate <= 0 or args.joint_rate <= 0:
        raise CliError("--rate and --joint-rate must be > 0")
    if args.first_seed < 0:
        raise CliError(f"--first-seed must be >= 0, got {args.first_seed}")
    settings = RecordSettings(task=args.task, demos=args.demos, out=args.out, first_seed=args.first_seed,
                              rate=args.rate, joint_rate=args.joint_rate, max_attempts=args.max_attempts,
                              overwrite=args.overwrite, randomize_camera=not args.fixed_camera,
                              randomize_object=not args.fixed_object, camera_distance=tuple(args.camera_distance))
    started = time.perf_counter()
    results = record(settings)
    kept = [r for r in results if r.path is not None]
    for failed in (r for r in results if r.path is None):
        print(f"seed {failed.seed} skipped: {failed.reason}")
    print(f"{len(kept)} demo(s) of {args.task} in {args.out} ({sum(r.frames for r in kept)} frames, "
          f"{time.perf_counter() - started:.1f} s)")
    if len(kept) < args.demos:
        raise CliError(f"only {len(kept)} of {args.demos} demos succeeded in {len(results)} seeds "
                       "(raise --max-attempts)")
    return 0
