"""kalm_franka_bridge: serves kalm_msgs/ExecuteTrajectory on a real Franka through franka_ros2.

Every goal goes through the safety layer (kalm_cell.safety) against the latest joint state. Dry run by default:
with `armed:=false` a checked trajectory is published on `~/planned` (JointTrajectory) and `~/planned_markers`
(tool path) and nothing is sent to the arm; since the arm stays put, a trajectory may start where the previous
dry-run one ended (the skill after its approach) instead of at the arm. With `armed:=true` the arm segments go to
the FollowJointTrajectory controller and the gripper steps to franka_msgs Move / Grasp. A cancel of our goal, its
client's lost lease (no heartbeat) and this bridge's shutdown (SIGINT / SIGTERM) all cancel the running controller
or gripper goal and wait, at most `server_timeout` s, for the cancel answer (the arm stops); a controller that
aborts or is preempted fails our goal with its reason.

An aborted arm goal (on the real robot: a reflex, after which franka_hardware deactivates itself and its
controllers) faults the bridge. With `error_recovery:=true` it calls franka_ros2's ErrorRecovery action at once and
says in the failed goal's message what the controller reported and how the recovery went; until a recovery
succeeds (retried at each new goal) every goal is refused unmoved. With `error_recovery:=false` the fault lasts
until the bridge is restarted. The bridge never resumes the aborted goal.
"""

from __future__ import annotations

import threading
import time
from functools import partial
from pathlib import Path

import numpy as np
import yaml
from action_msgs.msg import GoalStatus
from action_msgs.srv import CancelGoal
from control_msgs.action import FollowJointTrajectory
from franka_msgs.action import ErrorRecovery, Grasp, Move
from geometry_msgs.msg import Point, PoseStamped
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from tf2_msgs.msg import TFMessage
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import Marker, MarkerArray

from kalm_cell.bridge_common import Outcome, TrajectoryBridge
from kalm_cell.franka.steps import ArmStep, GripperSettings, GripperStep, execution_steps
from kalm_cell.safety import SafetyGuard, SafetySettings
from kalm_msgs.action import ExecuteTrajectory
from kalm_msgs_py.frames import CameraFrames, Transform, TransformTree, calibration_transforms
from kalm_msgs_py.joints import data_to_joint_state
from kalm_msgs_py.poses import matrix_to_pose
from kalm_msgs_py.tf import tf_message_to_transforms, transforms_to_tf_message
from kalm_msgs_py.trajectory import JointTrajectoryData, data_to_joint_trajectory
from kalm_planner.description import FrankaDescription, load_franka
from kalm_runtime import graph_names
from kalm_runtime.action_client import ActionClient
from kalm_runtime.node_runtime import declare, run_node, sensor_node
from kalm_runtime.qos import LATCHED, STATIC_TF_LISTENER, STATIC_TF_PUBLISHER

CAMERA_TF_MODES = {"driver", "tree", "off"}
DRIVER_TF_WARNING = 10.0  # s without the camera driver's chain on tf_static before the bridge says so


class CameraTf:
    """Puts a hand-eye calibration on tf_static (kalm_msgs_py.frames.calibration_transforms): with
    `from_driver`, base -> camera_link once (and whenever) the camera driver's camera_link -> colour optical
    chain arrives on tf_static; else at once the whole camera tree."""

    def __init__(self, node: Node, calibration: np.ndarray, base_frame: str, frames: CameraFrames,
                 from_driver: bool) -> None:
        self.node, self.calibration, self.base_frame, self.frames = node, calibration, base_frame, frames
        topic = node.resolve_topic_name(graph_names.TF_STATIC)
        self.publisher = node.create_publisher(TFMessage, topic, STATIC_TF_PUBLISHER)
        self.published: list[Transform] | None = None
        if not from_driver:
            self._publish(calibration_transforms(calibration, base_frame, frames, None))
            return
        self.driver_tree = TransformTree()
        node.create_subscription(TFMessage, topic, self._on_tf_static, STATIC_TF_LISTENER)
        self.warning = node.create_timer(DRIVER_TF_WARNING, self._warn_once)

    def _on_tf_static(self, msg: TFMessage) -> None:
        try:
            received = tf_message_to_transforms(msg, "tf_static")
        except ValueError as exc:
            self.node.get_logger().warning(f"tf_static: {exc}", throttle_duration_sec=10.0)
            return
        self.driver_tree.add(t for t in received if t.parent != self.base_frame)  # not our own base -> link
        transforms = calibration_transforms(self.calibration, self.base_frame, self.frames, self.driver_tree)
        if transforms is not None and not _same(transforms, self.published):
            self._publish(transforms)

    def _publish(self, transforms: list[Transform]) -> None:
        self.publisher.publish(transforms_to_tf_message(transforms, "camera tf"))
        self.published = transforms
        self.node.get_logger().info(f"camera calibration on tf_static: "
                                    f"{', '.join(f'{t.parent} -> {t.child}' for t in transforms)}")

    def _warn_once(self) -> None:
        self.warning.cancel()
        if self.published is None:
            self.node.get_logger().warning(
                f"no {self.frames.link} -> {self.frames.color_optical} from the camera driver on tf_static after "
                f"{DRIVER_TF_WARNING:.0f} s: base -> {self.frames.link} is not published yet (a driver without "
                "TF: camera_tf:=tree)")


def _same(transforms: list[Transform], published: list[Transform] | None) -> bool:
    return published is not None and len(transforms) == len(published) and all(
        a.parent == b.parent and a.child == b.child and np.allclose(a.matrix, b.matrix, atol=1e-9)
        for a, b in zip(transforms, published, strict=True))
# franka_ros2's joint_state_broadcaster publishes reliable; a best-effort subscriber also matches best-effort ones.
JOINT_STATE_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
POLL = 0.01
GRIPPER_TIMEOUT = 10.0  # s for a gripper move or grasp
RECOVERY_TIMEOUT = 10.0  # s for franka_ros2's ErrorRecovery (libfranka's automaticErrorRecovery)


class StepFailed(Exception):
    """One step of the execution failed; the message is the goal's failure reason."""


class FrankaBridge(TrajectoryBridge, Node):
    def __init__(self) -> None:
        super().__init__("franka_bridge")
        p = partial(declare, self)
        self.armed = p("armed", False, "false = dry run: check and publish, never send motion")
        variant = p("robot_variant", "fr3", "fr3 or panda (selects joint limits)")
        names = p("joint_names", [""], "arm joint names as on joint_states; [''] = variant default")
        self.controller_name = p("arm_controller_action", graph_names.FRANKA_ARM_CONTROLLER,
                                 "FollowJointTrajectory action of the arm controller")
        prefix = p("gripper_prefix", graph_names.FRANKA_GRIPPER_PREFIX, "franka gripper action prefix")
        self.error_recovery = p("error_recovery", True, "after an aborted arm goal (a reflex) call ErrorRecovery; "
                                                        "false: refuse every goal until restarted")
        self.recovery_name = p("error_recovery_action", graph_names.FRANKA_ERROR_RECOVERY,
                               "franka_ros2's ErrorRecovery action (franka_hardware's action_server)")
        self.finger_joint = p("finger_joint", "fr3_finger_joint1", "finger joint on joint_states (gripper state)")
        joint_topic = self.resolve_topic_name(p("joint_states_topic", graph_names.JOINT_STATES,
                                                "where franka_ros2 publishes joints (relayed to joint_states)"))
        self.base_frame = p("base_frame", graph_names.BASE_FRAME, "robot base frame: of the planned tool path and "
                                                                  "of a calibration that names no frame_id")
        self.server_timeout = p("server_timeout", 2.0, "s to wait for a controller action server")
        self.execution_margin = p("execution_margin", 5.0, "s allowed beyond a segment's duration")
        self.joint_state_grace = p("joint_state_grace", 5.0, "s a goal waits for the very first joint state")
        safety = SafetySettings(
            max_joint_state_age=p("max_joint_state_age", 0.5, "s; older joint states are stale"),
            max_tool_speed=p("max_tool_speed", 1.0, "m/s cap on the tool frame"),
            velocity_fraction=p("velocity_fraction", 0.9, "fraction of the joint velocity limits"))
        self.gripper_settings = GripperSettings(force=p("grasp_force", 30.0, "N"))
        action_name = p("action_name", graph_names.EXECUTE_TRAJECTORY, "the ExecuteTrajectory action served")
        description = FrankaDescription(variant=variant, joint_names=tuple(n for n in names if n))
        self.guard = SafetyGuard(load_franka(description), safety)
        self._group = ReentrantCallbackGroup()
        self._state_lock = threading.Lock()
        self._joint_state: tuple[np.ndarray, float] | None = None  # URDF-order positions, receive time
        self._gripper_open: bool | None = None
        self._fault: str | None = None  # the arm abort no ErrorRecovery has cleared yet (goals are refused)
        sensor_node(self).create_subscription(JointState, joint_topic, self._on_joint_state, JOINT_STATE_QOS)
        relayed = self.resolve_topic_name(graph_names.JOINT_STATES)
        self._relay = self.create_publisher(JointState, relayed, 10) if joint_topic != relayed else None
        self._planned = self.create_publisher(JointTrajectory, "~/planned", LATCHED)
        self._dry_run_end: np.ndarray | None = None  # last point of the last dry-run trajectory (URDF order)
        self._markers = self.create_publisher(MarkerArray, "~/planned_markers", LATCHED)
        self._controller = ActionClient(self, FollowJointTrajectory, self.controller_name, callback_group=self._group)
        self._move = ActionClient(self, Move, f"{prefix}/move", callback_group=self._group)
        self._grasp = ActionClient(self, Grasp, f"{prefix}/grasp", callback_group=self._group)
        self._recovery = ActionClient(self, ErrorRecovery, self.recovery_name, callback_group=self._group)
        self._publish_camera_pose(
            p("camera_calibration_file", "", "YAML hand-eye calibration (see docs)"),
            p("camera_tf", "driver", "the calibration on tf_static: driver = base -> camera_link, once the camera "
                                     "driver's camera_link -> optical chain is there; tree = the whole camera "
                                     "tree (a driver without TF); off = none"),
            p("camera_frame", graph_names.CAMERA_COLOR_OPTICAL_FRAME, "the calibrated colour optical frame"))
        self.serve_trajectories(action_name, self._group)
        self.get_logger().info(f"{'ARMED: trajectories will move the arm' if self.armed else 'dry run'} "
                               f"(controller {self.controller_name}, joints {list(self.guard.joint_names)})")

    # --- inputs -------------------------------------------------------------------------------------------
    def destroy_node(self) -> None:
        self.stop_motions()  # a running controller goal is cancelled, its answer awaited
        super().destroy_node()

    def _on_joint_state(self, msg: JointState) -> None:
        try:
            q = self.guard.franka.description.arm_positions(msg.name, msg.position)
        except ValueError as exc:
            self.get_logger().warning(f"{exc}", throttle_duration_sec=5.0)
            return
        with self._state_lock:
            self._joint_state = (q, time.monotonic())
        if self.finger_joint in msg.name:  # the gripper state decides whether a first open/close is needed
            width = 2.0 * msg.position[list(msg.name).index(self.finger_joint)]
            self._gripper_open = width >= self.gripper_settings.threshold * self.gripper_settings.open_width
        if self._relay is not None:
            self._relay.publish(msg)

    def _current_state(self) -> tuple[np.ndarray | None, float | None]:
        with self._state_lock:
            if self._joint_state is None:
                return None, None
            q, received = self._joint_state
            return q.copy(), time.monotonic() - received

    def _await_first_state(self) -> tuple[np.ndarray | None, float | None]:
        """Right after start-up the first joint state may still be on its way: wait for it (a bounded grace)."""
        deadline = time.monotonic() + self.joint_state_grace
        q, age = self._current_state()
        while q is None and time.monotonic() < deadline:
            time.sleep(POLL)
            q, age = self._current_state()
        return q, age

    def _publish_camera_pose(self, calibration_file: str, camera_tf: str, camera_frame: str) -> None:
        """Hand-eye calibration: YAML with `frame_id` and a 4x4 `camera_in_base` (colour optical frame), latched
        on camera/camera/pose and on tf_static as `camera_tf` says (kalm_msgs_py.frames.calibration_transforms)."""
        if not calibration_file:
            return
        try:
            data = yaml.safe_load(Path(calibration_file).read_text())
            matrix = np.asarray(data["camera_in_base"], dtype=float)
            pose = matrix_to_pose(matrix, "camera_in_base")
        except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError) as exc:
            raise ValueError(f"camera_calibration_file '{calibration_file}': {exc}") from None
        if camera_tf not in CAMERA_TF_MODES:
            raise ValueError(f"parameter camera_tf: '{camera_tf}' is not one of {sorted(CAMERA_TF_MODES)}")
        publisher = self.create_publisher(PoseStamped, graph_names.CAMERA_POSE, LATCHED)
        message = PoseStamped(pose=pose)
        message.header.frame_id = str(data.get("frame_id", self.base_frame))
        # Stamp 0: a calibration holds for every frame, also a bag's frames recorded before this start (perception
        # uses only frames taken since the camera pose changed).
        publisher.publish(message)
        if camera_tf != "off":
            self._camera_tf = CameraTf(self, matrix, message.header.frame_id,
                                       CameraFrames.of_color_optical(camera_frame), from_driver=camera_tf == "driver")

    # --- the action ---------------------------------------------------------------------------------------
    def run_trajectory(self, goal_handle, trajectory: JointTrajectoryData, gripper: np.ndarray) -> Outcome:
        """kalm_cell.bridge_common.TrajectoryBridge: safety check, then the dry run or (unless an abort is still
        unrecovered) the arm and gripper steps."""
        q, age = self._await_first_state()
        violations = self.guard.check(trajectory, q, age, gripper)
        if violations and not self.armed and self._dry_run_end is not None:
            # A dry run never moves the arm: the trajectory that follows a dry-run one (the skill after its
            # approach) starts where that one ended, so it is checked from there.
            violations = self.guard.check(trajectory, self._dry_run_end, age, gripper) and violations
        if violations:
            return Outcome("aborted", "rejected by the safety layer: " + "; ".join(str(v) for v in violations[:4]))
        self._publish_plan(goal_handle.request.trajectory, trajectory)
        if not self.armed:
            order = [list(trajectory.names).index(n) for n in self.guard.joint_names]
            self._dry_run_end = np.asarray(trajectory.positions, dtype=float)[-1, order]
            return Outcome("succeeded", "dry run (armed:=false): trajectory checked and published on ~/planned; "
                                        "not sent")
        if (refusal := self._refusal()) is not None:
            return Outcome("aborted", refusal)
        return self._run_steps(goal_handle, trajectory, gripper)

    # --- faults -------------------------------------------------------------------------------------------
    def _refusal(self) -> str | None:
        """Why a goal may not move the arm now (an unrecovered abort), or None; retries the recovery first."""
        if self._fault is None:
            return None
        if not self.error_recovery:
            return (f"refused, not sent: the arm has not recovered from an earlier abort ({self._fault}) and "
                    "error_recovery:=false: clear the robot's error (docs/robot.md) and restart the bridge")
        recovered, how = self._recover()
        if not recovered:
            return f"refused, not sent: the arm has not recovered from an earlier abort ({self._fault}): {how}"
        self.get_logger().info(f"{how}; the fault ({self._fault}) is cleared")
        self._fault = None
        return None

    def _after_abort(self, report: str) -> str:
        """Fault the bridge after an aborted arm goal, try to recover; the aborted goal's message."""
        self._fault = report
        if not self.error_recovery:
            return f"{report}; error_recovery:=false: further goals are refused until the bridge is restarted"
        recovered, how = self._recover()
        if recovered:
            self._fault = None
            return f"{report}; {how}"
        return f"{report}; {how}: further goals are refused until an error recovery succeeds"

    def _recover(self) -> tuple[bool, str]:
        """Call franka_ros2's ErrorRecovery (it clears the robot's error, it never moves the arm)."""
        name = f"error recovery {self.recovery_name}"
        if not self._recovery.wait_for_server(timeout_sec=self.server_timeout):
            return False, f"{name} is not available"
        try:
            handle = self._wait(self._recovery.send_goal_async(ErrorRecovery.Goal()), self.server_timeout, name)
            if not handle.accepted:
                return False, f"{name} rejected the goal"
            outcome = self._wait(handle.get_result_async(), RECOVERY_TIMEOUT, name)
        except StepFailed as exc:
            return False, str(exc)
        if outcome.status != GoalStatus.STATUS_SUCCEEDED:
            return False, f"{name} failed (status {outcome.status}; franka_hardware's log says why)"
        return True, f"{name} succeeded (the arm controller must be active again before it moves: docs/robot.md)"

    def _run_steps(self, goal_handle, trajectory: JointTrajectoryData, gripper: np.ndarray) -> Outcome:
        executed = 0
        try:
            for step in execution_steps(trajectory, gripper, self.gripper_settings, self._gripper_open):
                if (stop := self.stop_requested(goal_handle)) is not None:
                    raise StepFailed(f"{stop.reason}: stopped before the next step")
                if isinstance(step, ArmStep):
                    self._run_arm(goal_handle, step, len(trajectory.times))
                    executed = step.first_point + len(step.trajectory.times)
                else:
                    self._run_gripper(goal_handle, step)
                    executed = step.at_point + 1
        except StepFailed as exc:
            stop = self.stop_requested(goal_handle)
            return Outcome("canceled" if stop is not None and stop.status == "canceled" else "aborted", str(exc),
                           executed)
        return Outcome("succeeded", "executed", len(trajectory.times))

    def final_joint_state(self):
        q, _ = self._current_state()
        return None if q is None else data_to_joint_state(self.guard.joint_names, q)

    def _publish_plan(self, message: JointTrajectory, trajectory) -> None:
        self._planned.publish(message)
        order = [list(trajectory.names).index(n) for n in self.guard.joint_names]
        tool = self.guard.franka.tool_positions(trajectory.positions[:, order])
        marker = Marker(type=Marker.LINE_STRIP, action=Marker.ADD, ns="planned_tool_path", id=0,
                        points=[Point(x=float(x), y=float(y), z=float(z)) for x, y, z in tool])
        marker.header.frame_id = self.base_frame
        marker.scale.x = 0.005
        marker.color.r, marker.color.g, marker.color.a = 1.0, 0.6, 1.0
        self._markers.publish(MarkerArray(markers=[marker]))

    def _wait(self, future, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        while not future.done():
            if time.monotonic() > deadline:
                raise StepFailed(f"{what}: no answer within {timeout:.1f} s")
            time.sleep(POLL)
        return future.result()

    def _result(self, goal_handle, handle, timeout: float, what: str):
        """The result of a franka_ros2 goal; on a stop request (or no result within `timeout` s) the goal is
        cancelled and StepFailed names why."""
        future = handle.get_result_async()
        deadline = time.monotonic() + timeout
        while not future.done():
            if (stop := self.stop_requested(goal_handle)) is not None:
                raise StepFailed(f"{stop.reason}: {self._cancel(handle, what)}")
            if time.monotonic() > deadline:
                raise StepFailed(f"{what} did not finish within {timeout:.1f} s: {self._cancel(handle, what)}")
            time.sleep(POLL)
        return future.result()

    def _cancel(self, handle, what: str) -> str:
        """Cancel a franka_ros2 goal and wait (at most server_timeout s) for the answer; says how it went."""
        try:
            answer = self._wait(handle.cancel_goal_async(), self.server_timeout, f"{what} cancel")
        except StepFailed as exc:
            return f"cancelled the {what} goal ({exc})"
        if answer.return_code == CancelGoal.Response.ERROR_REJECTED:
            return f"the {what} refused to cancel its goal"
        return f"cancelled the {what} goal"

    def _run_arm(self, goal_handle, step: ArmStep, total_points: int) -> None:
        if not self._controller.wait_for_server(timeout_sec=self.server_timeout):
            raise StepFailed(f"arm controller {self.controller_name} is not available")
        goal = FollowJointTrajectory.Goal(trajectory=data_to_joint_trajectory(step.trajectory))

        def relay_feedback(feedback_msg) -> None:
            elapsed = feedback_msg.feedback.desired.time_from_start
            t = elapsed.sec + elapsed.nanosec * 1e-9
            index = step.first_point + int(np.searchsorted(step.trajectory.times, t))
            goal_handle.publish_feedback(ExecuteTrajectory.Feedback(
                point_index=min(index, total_points - 1), progress=min(1.0, (index + 1) / total_points),
                time_from_start=t))

        handle = self._wait(self._controller.send_goal_async(goal, feedback_callback=relay_feedback),
                            self.server_timeout, "arm controller goal")
        if not handle.accepted:
            raise StepFailed(f"arm controller {self.controller_name} rejected the trajectory")
        duration = float(step.trajectory.times[-1]) + self.execution_margin
        outcome = self._result(goal_handle, handle, duration, "arm controller")
        code, text = outcome.result.error_code, outcome.result.error_string
        report = f"(error_code {code}: {text or 'no reason'})"
        if outcome.status == GoalStatus.STATUS_ABORTED:  # a reflex, or another client's goal preempting ours
            raise StepFailed(self._after_abort(f"arm controller aborted the trajectory {report}"))
        if (stop := self.stop_requested(goal_handle)) is not None:
            raise StepFailed(f"{stop.reason}: the arm had stopped")
        if outcome.status != GoalStatus.STATUS_SUCCEEDED or code != FollowJointTrajectory.Result.SUCCESSFUL:
            canceled = outcome.status == GoalStatus.STATUS_CANCELED
            state = "cancelled or preempted" if canceled else f"status {outcome.status}"
            raise StepFailed(f"arm controller {state} the trajectory {report}")

    def _run_gripper(self, goal_handle, step: GripperStep) -> None:
        s = self.gripper_settings
        client, goal, name = ((self._move, Move.Goal(width=s.open_width, speed=s.speed), "move") if step.open else
                              (self._grasp, Grasp.Goal(width=s.grasp_width, speed=s.speed, force=s.force), "grasp"))
        if not step.open:
            goal.epsilon.inner, goal.epsilon.outer = s.epsilon_inner, s.epsilon_outer
        if not client.wait_for_server(timeout_sec=self.server_timeout):
            raise StepFailed(f"gripper action {name} is not available")
        handle = self._wait(client.send_goal_async(goal), self.server_timeout, f"gripper {name} goal")
        if not handle.accepted:
            raise StepFailed(f"gripper {name} rejected the goal at waypoint {step.at_point}")
        outcome = self._result(goal_handle, handle, GRIPPER_TIMEOUT, f"gripper {name}")
        if not outcome.result.success:
            raise StepFailed(f"gripper {name} failed at waypoint {step.at_point}: {outcome.result.error}")
        self._gripper_open = step.open


def main() -> int:
    return run_node(FrankaBridge)
