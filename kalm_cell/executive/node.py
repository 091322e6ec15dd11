"""kalm_executive: serves kalm/run_skill; the only node that commands motion.

Per trial: ask the perception node for keypoints in its latest frame, the policy node for candidates, the planner
for the first feasible one (with the latest joint state, and the depth image the keypoints were found in as the
collision scene: perception returns it, so this node needs no camera topic), then the bridge's
ExecuteTrajectory for the approach and the skill. Feedback per stage; cancel stops motion at once; every stage has
a time limit; the result says which stage failed and why, and a wait on a node that leaves the graph ends at once
naming it (kalm_cell.graph_watch). Anything the callback raises aborts the goal naming it. Publishes
kalm/executive/markers (keypoints, candidates, chosen).

`watch_object:=true`: during the approach, and during the execution until the tool (its pose from
`tool_pose_topic`) first comes within `watch_contact` m of a keypoint, the keypoints are detected again (every
`watch_period` s); when the object moved beyond `watch_move` / `watch_turn`, the arm is stopped and the trial
samples and plans again from where the arm is (feedback stage `replan`, at most `max_replans` times;
kalm_cell.executive.core). Between re-detections, every `watch_verify_period` s, perception's kalm/verify_keypoints
says whether the object is still where it was (depth only, a few ms); where perception serves none (or this node
sends the frames) the watch re-detects only.

`send_frames:=true` (a robot PC whose perception runs on another machine): this node reads the camera itself
(kalm_runtime.camera_feed, with perception's camera parameters) and sends the frame to detect in with the request,
so that one frame per trial crosses the link instead of the camera's stream (perception with
`camera_subscription:=false`).

Stopping (SIGINT/SIGTERM): `destroy_node` first ends the running goal (every wait here watches `stopping`): a
callback still blocked in a wait keeps the process alive after `run_node` returns, as rclpy's executor threads are
joined at interpreter exit (kalm launch then had to send SIGTERM).
"""

from __future__ import annotations

import threading
import time
from functools import partial

import numpy as np
from geometry_msgs.msg import Point, PoseStamped
from rclpy.action import ActionServer, CancelResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState
from visualization_msgs.msg import Marker, MarkerArray

from kalm_cell.executive.core import (
    TIMED_STAGES,
    ExecutiveSettings,
    MotionCheck,
    Plan,
    Stage,
    StageFailed,
    WatchSettings,
    run_trial,
)
from kalm_cell.graph_watch import GraphWatch, Watcher
from kalm_msgs.action import ExecuteTrajectory, RunSkill
from kalm_msgs.srv import CheckFeasibility, DetectKeypoints, SampleTrajectories, VerifyKeypoints
from kalm_msgs_py.kalm_types import (
    KeypointSet,
    TrajectoryCandidate,
    candidates_to_msg,
    keypoint_set_to_msg,
    msg_to_candidates,
    msg_to_keypoint_set,
)
from kalm_msgs_py.poses import matrix_to_pose
from kalm_msgs_py.trajectory import JointTrajectoryData, data_to_joint_trajectory, joint_trajectory_to_data
from kalm_runtime import graph_names
from kalm_runtime.action_client import ActionClient
from kalm_runtime.camera_feed import CameraFeed
from kalm_runtime.node_runtime import declare, run_node, sensor_node
from kalm_runtime.qos import LATCHED
from kalm_runtime.service_call import call_with_resend

POLL = 0.01
# An unanswered service request is sent again after this fraction of its stage's time limit (kalm_runtime.service_call).
RESEND_FRACTION = 0.5
BRIDGE_ANSWER_WAIT = 5.0  # s for the bridge to accept or reject a trajectory goal
STOP_WAIT = 3.0  # s destroy_node gives the running goal to end (its waits poll `stopping` every POLL)
TOOL_POSE_AGE = 0.5  # s after which the latest tool pose no longer says where the tool is


class RosBackends:
    """The executive core's backends, as ROS clients of the other nodes."""

    def __init__(self, node: ExecutiveNode, goal_handle):
        self.node = node
        self.goal_handle = goal_handle
        self.detection: DetectKeypoints.Response | None = None  # the latest, with the frame it was found in

    def cancelled(self) -> bool:
        return bool(self.goal_handle.is_cancel_requested) or self.node.stopping.is_set()

    def _interrupted(self, stage: Stage) -> StageFailed:
        return StageFailed(stage, "the executive is stopping" if self.node.stopping.is_set() else "cancelled")

    def _appeared(self, stage: Stage, ready, name: str, owner: str, action: bool = False) -> Watcher:
        """Wait (service_wait s at most) until `ready()`; then a watch on the node serving `name`."""
        deadline = time.monotonic() + self.node.service_wait
        while not ready():
            if self.cancelled():
                raise self._interrupted(stage)
            if time.monotonic() > deadline:
                raise StageFailed(stage, f"{owner} {'action' if action else 'service'} {name} is not available after "
                                         f"{self.node.service_wait:.1f} s (is the {owner} node running?)")
            time.sleep(POLL)
        server = self.node.watch.server(name, action)
        return self.node.watch.watcher([server] if server is not None else [])

    def _call(self, stage: Stage, owner: str, client, request, timeout: float):
        """The answer of an idempotent service that must report success."""
        response = self._answer(stage, owner, client, request, timeout)
        if not response.success:
            raise StageFailed(stage, f"{owner}: {response.message}")
        return response

    def _answer(self, stage: Stage, owner: str, client, request, timeout: float):
        name = self.node.resolve_service_name(client.srv_name)
        watcher = self._appeared(stage, client.service_is_ready, name, owner)
        response = call_with_resend(client, request, timeout, resend_after=timeout * RESEND_FRACTION,
                                    stop=lambda: self.cancelled() or watcher() is not None)
        if self.cancelled():
            raise self._interrupted(stage)
        if watcher.why is not None:
            raise StageFailed(stage, f"{owner}: {watcher.why}")
        if response is None:
            raise StageFailed(stage, f"{owner} service {name} did not answer within {timeout:.1f} s")
        return response

    def detect(self, skill: str, timeout: float) -> KeypointSet:
        response = self._call(Stage.DETECT, "perception", self.node.detect_client, self._detect_request(skill),
                              timeout)
        self.detection = response
        keypoints = msg_to_keypoint_set(response.keypoints)
        self.node.show(keypoints=keypoints)
        return keypoints

    def watch(self, skill: str, timeout: float) -> KeypointSet | None:
        """A re-detection while the arm moves; None when perception refused or failed (not an answer to act on)."""
        try:
            response = self._call(Stage.APPROACH, "perception", self.node.detect_client, self._detect_request(skill),
                                  timeout)
        except StageFailed as failure:
            self.node.get_logger().debug(f"re-detection ignored: {failure.reason}")
            return None
        return msg_to_keypoint_set(response.keypoints)

    def tool_position(self) -> np.ndarray | None:
        return self.node.tool_position()

    def verify(self, skill: str, keypoints: KeypointSet, timeout: float) -> tuple[str, str] | None:
        """Perception's placement check in its latest frame; None where it serves none (no wait for the service:
        the watch then re-detects only), with send_frames (perception has no latest frame) or on a failure."""
        client = self.node.verify_client
        if self.node.camera is not None or not client.service_is_ready():
            return None
        request = VerifyKeypoints.Request(skill=skill, keypoints=keypoint_set_to_msg(keypoints))
        response = call_with_resend(client, request, timeout, resend_after=timeout, stop=self.cancelled)
        if response is None or not response.success:
            self.node.get_logger().debug(f"placement check ignored: {getattr(response, 'message', 'no answer')}")
            return None
        return response.verdict, response.message

    def _detect_request(self, skill: str) -> DetectKeypoints.Request:
        """Detect in perception's latest frame, or (send_frames) in this node's latest, sent with the request."""
        if self.node.camera is None:
            return DetectKeypoints.Request(skill=skill, use_latest=True)
        try:
            frame = self.node.camera.latest(stop=self.cancelled)
        except LookupError as exc:
            raise StageFailed(Stage.DETECT, f"camera (send_frames): {exc}") from None
        if self.cancelled():
            raise self._interrupted(Stage.DETECT)
        return DetectKeypoints.Request(skill=skill, use_latest=False, color=frame.color, depth=frame.depth,
                                       camera_info=frame.camera_info,
                                       camera_pose=matrix_to_pose(frame.pose, "camera pose"))

    def sample(self, keypoints: KeypointSet, count: int, seed: int, timeout: float) -> list[TrajectoryCandidate]:
        request = SampleTrajectories.Request(keypoints=keypoint_set_to_msg(keypoints), num_samples=count, seed=seed)
        candidates = msg_to_candidates(self._call(Stage.SAMPLE, "policy", self.node.sample_client, request,
                                                  timeout).candidates)
        self.node.show(keypoints=keypoints, candidates=candidates)
        return candidates

    def plan(self, candidates: list[TrajectoryCandidate], keypoints: KeypointSet, timeout: float) -> Plan:
        request = self.node.feasibility_request(candidates, keypoints, self.detection)
        deadline = time.monotonic() + self.node.joint_state_wait
        while request is None:  # just started: the arm's first joint state may still be on its way
            if self.cancelled():
                raise self._interrupted(Stage.FEASIBILITY)
            if time.monotonic() > deadline:
                raise StageFailed(Stage.FEASIBILITY, f"no joint state on {self.node.joint_topic} within "
                                                     f"{self.node.joint_state_wait:.1f} s (is the arm bridge up?)")
            time.sleep(POLL)
            request = self.node.feasibility_request(candidates, keypoints, self.detection)
        response = self._answer(Stage.FEASIBILITY, "planner", self.node.feasibility_client, request, timeout)
        if response.chosen_index < 0:
            reasons = "; ".join(f"#{i}: {r}" for i, r in enumerate(response.rejection_reasons) if r)
            raise StageFailed(Stage.FEASIBILITY, f"no feasible candidate ({response.message}) {reasons}"[:600])
        approach = joint_trajectory_to_data(response.approach) if len(response.approach.points) > 1 else None
        plan = Plan(response.chosen_index, approach, joint_trajectory_to_data(response.execution),
                    np.asarray(response.execution_gripper, dtype=float))
        self.node.show(keypoints=keypoints, candidates=candidates, chosen=plan.chosen_index)
        return plan

    def execute(self, stage: Stage, trajectory: JointTrajectoryData, gripper: np.ndarray, timeout: float,
                check: MotionCheck | None = None) -> None:
        client = self.node.execute_client
        watcher = self._appeared(stage, client.server_is_ready, self.node.execute_action, "bridge", action=True)
        goal = ExecuteTrajectory.Goal(trajectory=data_to_joint_trajectory(trajectory),
                                      gripper=[float(g) for g in gripper])
        try:  # a cancel from here on reaches the bridge's goal through the result wait below
            handle = client.send_goal_and_wait(goal, BRIDGE_ANSWER_WAIT)
        except TimeoutError:
            raise StageFailed(stage, f"bridge did not answer the trajectory goal within {BRIDGE_ANSWER_WAIT:.1f} s") \
                from None
        if handle is None:
            raise StageFailed(stage, "the bridge rejected the trajectory goal")
        result_future = handle.get_result_async()
        deadline = time.monotonic() + timeout
        while not result_future.done():
            if watcher() is not None:
                raise StageFailed(stage, f"bridge: {watcher.why}")
            moved = check() if check is not None else None  # a re-detection: this loop waits for its answer
            if moved is not None:
                handle.cancel_goal_async()  # stop the arm, and wait until it is at rest before re-planning
                stopped = time.monotonic() + STOP_WAIT
                while not result_future.done() and time.monotonic() < stopped:
                    time.sleep(POLL)
                raise moved
            if self.cancelled() or time.monotonic() > deadline:
                handle.cancel_goal_async()  # stop the arm at once
                why = f"no result within {timeout:.1f} s: stopped" if not self.cancelled() else \
                    f"{self._interrupted(stage).reason}: arm stopped"
                raise StageFailed(stage, why)
            time.sleep(POLL)
        result = result_future.result().result
        if not result.success:
            raise StageFailed(stage, f"bridge: {result.message}")


class ExecutiveNode(Node):
    def __init__(self) -> None:
        super().__init__("kalm_executive")
        p = partial(declare, self)
        self.settings = ExecutiveSettings(
            candidates=p("candidates", 16, "trajectory candidates sampled per trial"),
            min_keypoints=p("min_keypoints", 3, "found keypoints needed to run"),
            detect_timeout=p("detect_timeout", 5.0, "s for keypoint detection"),
            sample_timeout=p("sample_timeout", 5.0, "s for trajectory sampling"),
            feasibility_timeout=p("feasibility_timeout", 10.0, "s for the feasibility check"),
            motion_margin=p("motion_margin", 10.0, "s allowed beyond a trajectory's duration"),
            watch=WatchSettings(
                enabled=p("watch_object", False, "detect the keypoints again until the tool touches the object; "
                                                 "re-plan when it moved"),
                period=p("watch_period", WatchSettings.period, "s between re-detections while watching"),
                contact_distance=p("watch_contact", WatchSettings.contact_distance,
                                   "m from the tool to a keypoint where the execution stops being watched"),
                move_threshold=p("watch_move", WatchSettings.move_threshold,
                                 "m the keypoints may move before the trial re-plans"),
                turn_threshold_deg=p("watch_turn", WatchSettings.turn_threshold_deg,
                                     "deg they may turn before the trial re-plans"),
                max_replans=p("max_replans", WatchSettings.max_replans, "re-plans before the trial gives up"),
                timeout=p("watch_timeout", WatchSettings.timeout, "s for one re-detection (a slower one is ignored)"),
                verify_period=p("watch_verify_period", WatchSettings.verify_period,
                                "s between placement checks (perception's verify_keypoints) while watching; 0: none"),
                verify_timeout=p("watch_verify_timeout", WatchSettings.verify_timeout,
                                 "s for one placement check"),
                verify_confirm=p("watch_verify_confirm", WatchSettings.verify_confirm,
                                 "'moved' placement checks in a row that re-plan in the approach without waiting "
                                 "for a re-detection; 0: a re-detection decides")))
        self.planning_time_limit = p("planning_time_limit", 0.0, "s per candidate; 0 = planner default")
        # Resolved here (namespace and remaps): the sensor node that subscribes takes no remaps of its own.
        self.joint_topic = self.resolve_topic_name(p("joint_states_topic", graph_names.JOINT_STATES, "joint states"))
        self.joint_state_wait = p("joint_state_wait", 5.0, "s to wait for the first joint state")
        # Separate from the stage limits, which bound the work: a graph just started on 2 loaded cores took over 5 s
        # before this node saw a service that was already up (the trial then failed although every node was
        # running). Nothing moves while waiting.
        self.service_wait = p("service_wait", 15.0, "s to wait for a service or the bridge's action to appear")
        send_frames = p("send_frames", False, "read the camera here and send the frame to detect in with the "
                                              "request (perception on another machine); false: perception's latest")
        self.camera = CameraFeed(self) if send_frames else None
        self.base_frame = self.camera.base_frame if self.camera else p(
            "base_frame", graph_names.BASE_FRAME, "robot base frame: of markers without a frame")
        group = ReentrantCallbackGroup()
        self.detect_client = self.create_client(DetectKeypoints, p(
            "detect_service", graph_names.DETECT_KEYPOINTS, "perception service"), callback_group=group)
        self.verify_client = self.create_client(VerifyKeypoints, p(
            "verify_service", graph_names.VERIFY_KEYPOINTS, "perception's placement check"), callback_group=group)
        self.sample_client = self.create_client(SampleTrajectories, p(
            "sample_service", graph_names.SAMPLE_TRAJECTORIES, "policy service"), callback_group=group)
        self.feasibility_client = self.create_client(CheckFeasibility, p(
            "feasibility_service", graph_names.CHECK_FEASIBILITY, "planner service"), callback_group=group)
        execute_action = p("execute_action", graph_names.EXECUTE_TRAJECTORY, "the bridge's action")
        # heartbeat: the bridge stops the arm within its lease when this node dies (kalm_cell.bridge_common)
        self.execute_client = ActionClient(self, ExecuteTrajectory, execute_action, callback_group=group,
                                           heartbeat=True)
        self.execute_action = self.resolve_topic_name(execute_action)  # for messages: the name it resolves to
        self._joint_state: JointState | None = None
        self._lock = threading.Lock()
        sensor_node(self).create_subscription(JointState, self.joint_topic, self._on_joint_state, 10)
        self._tool: tuple[float, np.ndarray] | None = None  # (monotonic receipt time, position in base_frame)
        tool_topic = self.resolve_topic_name(p("tool_pose_topic", graph_names.TOOL_POSE,
                                               "the tool pose (base frame), read with watch_object"))
        # franka_robot_state_broadcaster stamps the pose with the URDF's root link (franka_semantic_components)
        self.tool_frame = p("tool_pose_frame", "", "a frame of the tool pose that coincides with base_frame "
                            "(e.g. fr3_link0); empty: base_frame only")
        if self.settings.watch.enabled:
            sensor_node(self).create_subscription(PoseStamped, tool_topic, self._on_tool_pose,
                                                  qos_profile_sensor_data)
        self.markers = self.create_publisher(MarkerArray, graph_names.EXECUTIVE_MARKERS, LATCHED)
        self.watch = GraphWatch(self)
        self.stopping = threading.Event()
        self._busy = threading.Lock()
        ActionServer(self, RunSkill, graph_names.RUN_SKILL, execute_callback=self._run,
                     cancel_callback=lambda _: CancelResponse.ACCEPT, callback_group=group)

    def _on_joint_state(self, msg: JointState) -> None:
        with self._lock:
            self._joint_state = msg

    def _on_tool_pose(self, msg: PoseStamped) -> None:
        if msg.header.frame_id not in ("", self.base_frame, self.tool_frame):  # not comparable with the keypoints
            self.get_logger().warning(
                f"the tool pose comes in frame '{msg.header.frame_id}', not base_frame '{self.base_frame}': the "
                "execution is not watched (set tool_pose_frame if that frame coincides with the base)",
                once=True)
            return
        position = np.array([msg.pose.position.x, msg.pose.position.y, msg.pose.position.z])
        with self._lock:
            self._tool = (time.monotonic(), position)

    def tool_position(self) -> np.ndarray | None:
        """The tool's position from the latest pose, None without one received in the last TOOL_POSE_AGE s."""
        with self._lock:
            tool = self._tool
        return tool[1] if tool is not None and time.monotonic() - tool[0] <= TOOL_POSE_AGE else None

    def feasibility_request(self, candidates: list[TrajectoryCandidate], keypoints: KeypointSet,
                            detection: DetectKeypoints.Response | None = None) -> CheckFeasibility.Request | None:
        """None without a joint state yet. The detection's depth (if it carries one) is the collision scene."""
        with self._lock:
            joint_state = self._joint_state
        if joint_state is None:
            return None
        request = CheckFeasibility.Request(candidates=candidates_to_msg(candidates, keypoints.frame_id),
                                           start_state=joint_state, planning_time_limit=self.planning_time_limit)
        if detection is not None and len(detection.depth.data):
            request.depth, request.camera_info = detection.depth, detection.camera_info
            request.camera_pose = detection.camera_pose
        request.keypoint_positions = [Point(x=float(x), y=float(y), z=float(z))
                                      for x, y, z in keypoints.positions()[[k.found for k in keypoints.keypoints]]]
        return request

    def show(self, keypoints: KeypointSet, candidates: list[TrajectoryCandidate] = (), chosen: int = -1) -> None:
        markers = [Marker(action=Marker.DELETEALL)]
        for k in keypoints.keypoints:
            if k.found:
                marker = self._marker(Marker.SPHERE, "keypoints", k.id, keypoints.frame_id or self.base_frame,
                                      (0.1, 0.8, 0.2, 1.0))
                marker.pose.position = Point(x=float(k.position[0]), y=float(k.position[1]), z=float(k.position[2]))
                marker.scale.x = marker.scale.y = marker.scale.z = 0.015
                markers.append(marker)
        for index, candidate in enumerate(candidates):
            colour = (1.0, 0.5, 0.0, 1.0) if index == chosen else (0.3, 0.5, 1.0, 0.35)
            marker = self._marker(Marker.LINE_STRIP, "candidates", index, candidate.frame_id or self.base_frame,
                                  colour)
            marker.scale.x = 0.006 if index == chosen else 0.002
            marker.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in candidate.poses[:, :3, 3]]
            markers.append(marker)
        self.markers.publish(MarkerArray(markers=markers))

    @staticmethod
    def _marker(kind: int, ns: str, marker_id: int, frame: str, rgba: tuple) -> Marker:
        marker = Marker(type=kind, action=Marker.ADD, ns=ns, id=int(marker_id))
        marker.header.frame_id = frame
        marker.pose.orientation.w = 1.0
        marker.color.r, marker.color.g, marker.color.b, marker.color.a = rgba
        return marker

    def destroy_node(self) -> None:
        """End the running goal first (its waits watch `stopping`), then destroy the node."""
        self.stopping.set()
        if self._busy.acquire(timeout=STOP_WAIT):
            self._busy.release()
        super().destroy_node()

    def _run(self, goal_handle) -> RunSkill.Result:
        result = RunSkill.Result()
        if not self._busy.acquire(blocking=False):
            goal_handle.abort()
            result.reason = "another run_skill goal is executing"
            return result
        try:
            return self._trials(goal_handle, result)
        except Exception as exc:  # a bug or a malformed answer: the client reads what it was, never an empty reason
            self.get_logger().error(f"run_skill failed: {type(exc).__name__}: {exc}")
            result.success = False
            result.reason = f"executive error: {type(exc).__name__}: {exc}"
            goal_handle.abort()
            return result
        finally:
            self._busy.release()

    def _trials(self, goal_handle, result: RunSkill.Result) -> RunSkill.Result:
        request = goal_handle.request
        backends = RosBackends(self, goal_handle)
        for trial in range(max(1, request.trials)):
            started = time.monotonic()

            def feedback(stage: Stage, detail: str, trial=trial, started=started) -> None:
                if stage == Stage.REPLAN:
                    self.get_logger().warning(f"trial {trial}: re-planning: {detail}")
                goal_handle.publish_feedback(RunSkill.Feedback(stage=stage.value, trial=trial, detail=detail,
                                                               elapsed=time.monotonic() - started))

            outcome = run_trial(backends, request.skill, self.settings, seed=trial, dry_run=request.dry_run,
                                on_stage=feedback)
            result.trials_run += 1
            result.trials_succeeded += int(outcome.success)
            result.stage_times = [float(outcome.stage_times.get(s, 0.0)) for s in TIMED_STAGES[:3]] + \
                [float(outcome.stage_times.get(Stage.APPROACH, 0.0) + outcome.stage_times.get(Stage.EXECUTE, 0.0))]
            if not outcome.success:
                result.reason = outcome.reason
                self.get_logger().warning(f"trial {trial}: {outcome.reason}")
            if self.stopping.is_set():
                goal_handle.abort()
                result.reason = "the executive is stopping" + (f": {result.reason}" if result.reason else "")
                return result
            if goal_handle.is_cancel_requested:
                goal_handle.canceled()
                result.reason = result.reason or "cancelled"
                return result
        result.success = result.trials_succeeded == result.trials_run
        if result.success:  # a reason here too: a result never has an empty one (what ran, on success)
            result.reason = outcome.reason if result.trials_run == 1 else \
                f"{result.trials_run}/{result.trials_run} trials ran; the last: {outcome.reason}"
            goal_handle.succeed()
        else:
            goal_handle.abort()
        return result


def main() -> int:
    return run_node(ExecutiveNode)
