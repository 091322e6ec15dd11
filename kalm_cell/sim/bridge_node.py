"""kalm_sim_bridge: the MuJoCo Franka cell on the real cell's topics, with the ExecuteTrajectory action.

Every name is relative (kalm_runtime.graph_names): the absolute names below are those of an un-namespaced cell.
Publishes (stamps in simulation time, also on /clock):
- /joint_states (sensor_msgs/JointState): arm joints named as configured + the two finger joints;
- /camera/camera/color/image_raw (rgb8), /camera/camera/color/camera_info,
  /camera/camera/aligned_depth_to_color/image_raw (16UC1 mm) and .../aligned_depth_to_color/camera_info,
  as realsense2_camera does with align_depth.enable:=true (reliable, keep last 2: kalm_runtime.qos);
- /camera/camera/pose (geometry_msgs/PoseStamped, latched): the colour optical frame in the robot base frame,
  re-published after every reset (the scene camera only moves on reset), and the same pose on /tf_static
  (tf2_msgs/TFMessage, static-TF QoS): base -> camera_link -> camera_{color,depth}_frame ->
  camera_{color,depth}_optical_frame, realsense2_camera's tree (kalm_msgs_py.frames.camera_transforms);
- optionally the wrist camera on /wrist_camera/camera/... (its pose changes every frame, sensor-data QoS);
- /franka_robot_state_broadcaster/current_pose (PoseStamped, best effort as franka_ros2): the tool frame;
- evaluation only: /kalm/sim/task_state (kalm_msgs/TaskState; `success` = the task's check has held at some
  time since the reset, Meta-World's episode success; `summary` = where the task's measure stands against that
  check and by how much it misses it, the tool's closest approach to the keypoint site), /kalm/sim/object_pose
  (PoseStamped),
  /kalm/sim/keypoints (kalm_msgs/KeypointSet: the object's oracle keypoints in the base frame).
Serves /kalm/execute_trajectory (kalm_msgs/ExecuteTrajectory; every goal re-checked by the shared safety layer,
a rejection names the limit and waypoint and nothing moves; the arm is brought to rest on a cancel, when the goal's
client stops sending heartbeats, and at shutdown), /kalm/sim/reset (kalm_msgs/ResetCell) and
/kalm/sim/perturb_object (kalm_msgs/PerturbObject: nudge the object during a trial).
"""

from __future__ import annotations

import queue
import threading
import time
from functools import partial

import numpy as np
from geometry_msgs.msg import PoseStamped
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, JointState
from tf2_msgs.msg import TFMessage

from kalm_cell.bridge_common import Outcome, TrajectoryBridge
from kalm_cell.sim.bridge import BridgeConfig, BridgeOutputs, SimBridge
from kalm_cell.sim.camera import RgbdFrame
from kalm_cell.sim.cell import CellConfig
from kalm_cell.sim.limits import TrajectoryRejected
from kalm_cell.sim.randomization import Perturbation, RandomizationConfig, random_perturbation
from kalm_cell.sim.tasks import DEFAULT_TASK, task_names
from kalm_msgs.action import ExecuteTrajectory
from kalm_msgs.msg import KeypointSet as KeypointSetMsg
from kalm_msgs.msg import TaskState
from kalm_msgs.srv import PerturbObject, ResetCell
from kalm_msgs_py.camera import Intrinsics, intrinsics_to_camera_info
from kalm_msgs_py.frames import CameraFrames, camera_transforms
from kalm_msgs_py.image import array_to_image, metres_to_depth_image
from kalm_msgs_py.joints import data_to_joint_state
from kalm_msgs_py.kalm_types import Keypoint, KeypointSet, keypoint_set_to_msg
from kalm_msgs_py.poses import matrix_to_pose
from kalm_msgs_py.stamps import make_header, seconds_to_time
from kalm_msgs_py.tf import transforms_to_tf_message
from kalm_msgs_py.trajectory import JointTrajectoryData
from kalm_planner.description import FrankaDescription
from kalm_runtime import graph_names
from kalm_runtime.node_runtime import declare, run_node
from kalm_runtime.qos import LATCHED, STATIC_TF_PUBLISHER, camera_qos

BEST_EFFORT = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
WRIST_PREFIX = graph_names.WRIST_CAMERA_PREFIX
POLL = 0.005  # s between checks of a running trajectory
FEEDBACK_PERIOD = 0.1  # s (wall) between action feedback messages
SETTLE = 1.0  # s (simulation) allowed after a trajectory's end to reach its last waypoint
FINAL_TOLERANCE = 0.02  # rad between the last waypoint and the arm for success


class CameraPublishers:
    """Colour, aligned depth and both camera_infos of one camera, on realsense2_camera's names."""

    def __init__(self, node: Node, prefix: str, frame_id: str):
        self.frame_id = frame_id
        qos = camera_qos("reliable")  # as realsense2_camera (SYSTEM_DEFAULT); best-effort readers match it too
        self.color = node.create_publisher(Image, f"{prefix}/color/image_raw", qos)
        self.color_info = node.create_publisher(CameraInfo, f"{prefix}/color/camera_info", qos)
        self.depth = node.create_publisher(Image, f"{prefix}/aligned_depth_to_color/image_raw", qos)
        self.depth_info = node.create_publisher(CameraInfo, f"{prefix}/aligned_depth_to_color/camera_info", qos)

    def publish(self, frame: RgbdFrame) -> None:
        k = frame.intrinsics
        info = intrinsics_to_camera_info(Intrinsics(k.width, k.height, k.fx, k.fy, k.cx, k.cy), self.frame_id,
                                         frame.stamp)
        self.color.publish(array_to_image(frame.rgb, "rgb8", self.frame_id, frame.stamp))
        self.color_info.publish(info)
        self.depth.publish(metres_to_depth_image(frame.depth, "16UC1", self.frame_id, frame.stamp))
        self.depth_info.publish(info)


class SimBridgeNode(TrajectoryBridge, Node):
    def __init__(self) -> None:
        super().__init__("sim_bridge")
        p = partial(declare, self)
        variant = p("robot_variant", "fr3", "fr3 or panda: joint limits and default joint names")
        names = [n for n in p("joint_names", [""], "arm joint names on joint_states; [''] = variant default") if n]
        description = FrankaDescription(variant=variant, joint_names=tuple(names))
        randomization = RandomizationConfig(
            object_pose=p("randomize_object", True, "random object translation and yaw per seed"),
            camera_pose=p("randomize_camera", True, "random scene-camera elevation/azimuth/distance per seed"),
            lighting=p("randomize_lighting", False, "random light direction and intensity per seed"),
            depth_noise=p("depth_noise", False, "depth noise growing with depth squared, and dropout"),
            distance_range=tuple(float(d) for d in p("camera_distance", [1.5, 2.0],
                                                      "scene camera distance range [min, max] in m")))
        config = BridgeConfig(
            task=str(p("task", DEFAULT_TASK, f"the sim task: {', '.join(task_names())}")),
            seed=p("seed", 0, "scene seed at start-up"),
            control_period=p("control_period", 0.01, "s of simulation per tick (joint state period)"),
            camera_rate=p("camera_rate", 30.0, "Hz (simulation time) of RGBD frames"),
            state_rate=p("state_rate", 10.0, "Hz of task state and ground truth"),
            real_time=p("real_time", True, "true: pace to the wall clock; false: as fast as possible"),
            wrist_camera=p("wrist_camera", False, "also render and publish the wrist camera"),
            cell=CellConfig(description=description, randomization=randomization))
        self.base_frame = p("base_frame", graph_names.BASE_FRAME, "robot base frame (the sim world): of every pose")
        camera_frame = p("camera_frame", graph_names.CAMERA_COLOR_OPTICAL_FRAME,
                         "scene camera colour optical frame, <camera name>_color_optical_frame (names its TF tree)")
        self.camera_frames = CameraFrames.of_color_optical(camera_frame)
        action_name = p("action_name", graph_names.EXECUTE_TRAJECTORY, "the ExecuteTrajectory action served")
        self.joint_names = list(description.joint_names) + [f"{variant}_finger_joint1", f"{variant}_finger_joint2"]
        self.arm_joint_names = list(description.joint_names)

        self.bridge = SimBridge(config)
        self._latest: BridgeOutputs | None = None
        self._published_camera: np.ndarray | None = None  # extrinsics last sent on the camera-pose topic
        self._clock_publisher = self.create_publisher(Clock, graph_names.CLOCK, 10)
        self._joints = self.create_publisher(JointState, graph_names.JOINT_STATES, 10)
        self._tool = self.create_publisher(PoseStamped, graph_names.TOOL_POSE, BEST_EFFORT)
        self._scene = CameraPublishers(self, graph_names.CAMERA_PREFIX, camera_frame)
        self._camera_pose = self.create_publisher(PoseStamped, graph_names.CAMERA_POSE, LATCHED)
        self._tf_static = self.create_publisher(TFMessage, graph_names.TF_STATIC, STATIC_TF_PUBLISHER)
        self._wrist = CameraPublishers(self, WRIST_PREFIX, "wrist_camera_color_optical_frame")
        self._wrist_pose = self.create_publisher(PoseStamped, f"{WRIST_PREFIX}/pose", qos_profile_sensor_data)
        self._task_state = self.create_publisher(TaskState, graph_names.SIM_TASK_STATE, 10)
        self._object_pose = self.create_publisher(PoseStamped, graph_names.SIM_OBJECT_POSE, 10)
        self._keypoints = self.create_publisher(KeypointSetMsg, graph_names.SIM_KEYPOINTS, 10)
        group = ReentrantCallbackGroup()
        self.serve_trajectories(action_name, group)
        self.create_service(ResetCell, graph_names.SIM_RESET, self._reset, callback_group=group)
        self.create_service(PerturbObject, graph_names.SIM_PERTURB, self._perturb, callback_group=group)
        self._stop = threading.Event()
        # Bounded: when publishing falls behind, stepping waits (nothing is dropped; real time slips).
        self._outbox: queue.Queue[BridgeOutputs | None] = queue.Queue(maxsize=3)
        self._publisher_thread = threading.Thread(target=self._publish_loop, name="kalm-sim-publish", daemon=True)
        self._publisher_thread.start()
        self._thread = threading.Thread(target=self._run, name="kalm-sim-stepping", daemon=True)
        self._thread.start()
        self.get_logger().info(f"sim cell up: task {config.task} seed {config.seed}, "
                               f"{'real time' if config.real_time else 'as fast as possible'}, "
                               f"camera {config.camera_rate} Hz, joints {self.arm_joint_names}")

    def _run(self) -> None:
        try:
            self.bridge.run(self._outbox.put, self._stop)
        except Exception as exc:  # the stepping thread must not die silently
            self.get_logger().fatal(f"simulation stopped: {type(exc).__name__}: {exc}")
            raise
        finally:
            self._outbox.put(None)

    def _publish_loop(self) -> None:
        """Message conversion and publishing, on its own thread so it overlaps the next physics + render."""
        while (out := self._outbox.get()) is not None:
            self._publish(out)

    def destroy_node(self) -> None:
        self.stop_motions()  # while the stepping thread still runs: it brings the arm to rest
        self._stop.set()
        while not self._outbox.empty():  # unblock a stepping thread waiting on a full outbox
            self._outbox.get_nowait()
        self._thread.join(timeout=5.0)
        self._publisher_thread.join(timeout=5.0)
        super().destroy_node()

    # --- outputs (stepping thread) ------------------------------------------------------------------------
    def _publish(self, out: BridgeOutputs) -> None:
        stamp = out.time
        self._clock_publisher.publish(Clock(clock=seconds_to_time(stamp)))
        joints = out.joints
        self._joints.publish(data_to_joint_state(self.joint_names, joints.position, joints.velocity, joints.effort,
                                                 stamp=stamp))
        self._tool.publish(self._pose(out.tool_pose, stamp, self.base_frame))
        if out.scene_frame is not None:
            self._scene.publish(out.scene_frame)
            # Sent with the first frame seen from a new camera pose, stamped like it: frames rendered before a
            # reset still sit in the outbox, so a flag set by the reset would send their (old) pose instead.
            extrinsics = out.scene_frame.extrinsics
            if self._published_camera is None or not np.array_equal(extrinsics, self._published_camera):
                self._tf_static.publish(transforms_to_tf_message(
                    camera_transforms(extrinsics, self.base_frame, self.camera_frames, stamp), "camera tf"))
                self._camera_pose.publish(self._pose(extrinsics, stamp, self.base_frame))
                self._published_camera = extrinsics.copy()
        if out.wrist_frame is not None:
            self._wrist.publish(out.wrist_frame)
            self._wrist_pose.publish(self._pose(out.wrist_frame.extrinsics, stamp, self.base_frame))
        if out.truth is not None:
            truth = out.truth
            self._task_state.publish(TaskState(header=make_header(self.base_frame, stamp), task=truth.task,
                                               seed=truth.seed, success=truth.status.success,
                                               progress=truth.status.progress, quantity=truth.status.quantity,
                                               summary=truth.status.summary))
            self._object_pose.publish(self._pose(truth.object_pose, stamp, self.base_frame))
            keypoints = [Keypoint(id=i, position=position) for i, position in enumerate(truth.keypoints.values())]
            self._keypoints.publish(keypoint_set_to_msg(KeypointSet(
                skill=truth.task, keypoints=keypoints, frame_id=self.base_frame,
                camera_frame=self._scene.frame_id, stamp=stamp)))
        self._latest = out

    @staticmethod
    def _pose(matrix: np.ndarray, stamp: float, frame: str) -> PoseStamped:
        return PoseStamped(header=make_header(frame, stamp), pose=matrix_to_pose(matrix))

    # --- reset --------------------------------------------------------------------------------------------
    def _reset(self, request: ResetCell.Request, response: ResetCell.Response) -> ResetCell.Response:
        if self.gate.running.locked():
            response.success, response.message = False, "a trajectory is executing: cancel it before a reset"
            return response
        task = request.task or None
        try:
            sample = self.bridge.request(lambda _cell: self.bridge.reset(int(request.seed), task)).result(30.0)
        except ValueError as exc:
            response.success, response.message = False, str(exc)
            return response
        response.success = True
        response.message = (f"task {sample.task} seed {sample.seed}: object at "
                            f"({sample.object_xy[0]:.3f}, {sample.object_xy[1]:.3f}) yaw "
                            f"{np.degrees(sample.object_yaw):.1f} deg")
        return response

    def _perturb(self, request: PerturbObject.Request,
                 response: PerturbObject.Response) -> PerturbObject.Response:
        nudge = random_perturbation(int(request.seed)) if request.random else \
            Perturbation(float(request.dx), float(request.dy), float(request.dyaw))
        if not all(np.isfinite([nudge.dx, nudge.dy, nudge.dyaw])):
            response.success, response.message = False, f"dx, dy, dyaw must be finite: {nudge}"
            return response
        try:
            pose = self.bridge.request(lambda cell: cell.move_object(nudge)).result(10.0)
        except RuntimeError as exc:
            response.success, response.message = False, str(exc)
            return response
        response.success = True
        response.dx, response.dy, response.dyaw = nudge.dx, nudge.dy, nudge.dyaw
        response.object_pose = matrix_to_pose(pose)
        response.message = (f"object moved by ({nudge.dx:+.3f}, {nudge.dy:+.3f}) m, {np.degrees(nudge.dyaw):+.1f} deg: "
                            f"now at ({pose[0, 3]:.3f}, {pose[1, 3]:.3f})")
        self.get_logger().info(response.message)
        return response

    # --- the action (kalm_cell.bridge_common.TrajectoryBridge) --------------------------------------------
    def run_trajectory(self, goal_handle, trajectory: JointTrajectoryData, gripper: np.ndarray) -> Outcome:
        try:
            checked, start_time = self.bridge.execute(list(trajectory.names), trajectory.positions, trajectory.times,
                                                      [float(g) for g in gripper]).result(timeout=10.0)
        except TrajectoryRejected as exc:
            return Outcome("aborted", f"rejected: {exc}")
        return self._follow(goal_handle, checked, start_time)

    def _follow(self, goal_handle, checked, start_time: float) -> Outcome:
        duration = float(checked.times[-1])
        next_feedback = 0.0
        while True:
            out = self._latest
            stop = self.stop_requested(goal_handle)
            if stop is not None:
                self.bridge.request(lambda cell: cell.stop_trajectory()).result(timeout=5.0)
                executed = 0 if out is None else out.execution.point_index + 1
                return Outcome(stop.status, f"{stop.reason}: the arm was brought to rest", executed)
            if out is not None and out.time >= start_time:
                elapsed = out.time - start_time
                if time.monotonic() >= next_feedback:
                    goal_handle.publish_feedback(ExecuteTrajectory.Feedback(
                        point_index=out.execution.point_index, progress=min(1.0, elapsed / duration),
                        time_from_start=elapsed))
                    next_feedback = time.monotonic() + FEEDBACK_PERIOD
                error = float(np.abs(out.joints.position[:7] - checked.positions[-1]).max())
                if elapsed >= duration and error <= FINAL_TOLERANCE:
                    return Outcome("succeeded", "executed", len(checked.times))
                if elapsed >= duration + SETTLE:
                    return Outcome("aborted", f"did not reach the last waypoint: {error:.3f} rad off {SETTLE} s after "
                                              "the trajectory's end (blocked by contact?)", len(checked.times))
            time.sleep(POLL)

    def final_joint_state(self):
        out = self._latest
        return None if out is None else data_to_joint_state(self.joint_names, out.joints.position, stamp=out.time)


def main() -> int:
    return run_node(SimBridgeNode)
