"""kalm_perception: serves kalm/detect_keypoints for a loaded skill; publishes markers and an annotated image.

Subscribes colour, aligned depth and camera_info (sensor-data QoS) and pairs them by approximate time (nearest
stamps within `sync_slop`; message_filters is not available from pip). The camera pose comes from the request,
or, when `use_latest` is set, from the graph: from /tf_static when it carries a chain `base_frame` -> `camera_frame`
(the sim bridge publishes one; realsense2_camera's camera_link -> optical frames plus a base -> camera_link calibration
make one too), else from the PoseStamped on camera/camera/pose, else from the `camera_pose` parameter (a static,
calibrated camera that nobody publishes). A PoseStamped newer than the TF chain wins (a camera that just moved, whose
/tf_static is still on its way). The node logs which source it uses whenever that changes. tf2_ros has no pip wheel,
so /tf_static is subscribed directly and chains are composed by kalm_msgs_py.frames.TransformTree.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from functools import partial

import cv2
import numpy as np
from geometry_msgs.msg import PoseStamped
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import Marker, MarkerArray

from kalm_msgs.srv import DetectKeypoints
from kalm_msgs_py.camera import camera_info_to_intrinsics
from kalm_msgs_py.errors import MessageFormatError
from kalm_msgs_py.frames import TransformTree
from kalm_msgs_py.image import array_to_image, color_to_rgb, depth_to_metres
from kalm_msgs_py.kalm_types import Keypoint, KeypointSet, keypoint_set_to_msg
from kalm_msgs_py.poses import matrix_to_pose, pose_to_matrix, xyz_quaternion_to_matrix
from kalm_msgs_py.stamps import time_to_seconds
from kalm_msgs_py.tf import transform_stamped_to_transform
from kalm_perception.detect import Detection, KeypointDetector
from kalm_perception.geometry import FrameError, RGBDFrame
from kalm_perception.proposal import ProposalError, make_locator
from kalm_perception.registration.config import RegistrationConfig, WindowConfig
from kalm_runtime import graph_names
from kalm_runtime.node_runtime import declare, run_node, sensor_node
from kalm_runtime.qos import STATIC_TF_LISTENER, camera_qos

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def nearest(buffer: deque, stamp: float, slop: float):
    """The buffered (stamp, msg) nearest `stamp` within `slop` seconds, or None."""
    best = min(buffer, key=lambda item: abs(item[0] - stamp), default=None)
    return best if best is not None and abs(best[0] - stamp) <= slop else None


class PerceptionNode(Node):
    def __init__(self) -> None:
        super().__init__("kalm_perception")
        p = partial(declare, self)
        skill_dir = p("skill_dir", "", "skill directory written by `kalm distill`")
        # Resolved here (namespace and remaps): the sensor node that subscribes takes no remaps of its own.
        self.color_topic = self.resolve_topic_name(p("color_topic", graph_names.COLOR_IMAGE, "colour image"))
        self.depth_topic = self.resolve_topic_name(p("depth_topic", graph_names.ALIGNED_DEPTH,
                                                     "depth aligned to colour (16UC1 mm or 32FC1 m)"))
        self.camera_info_topic = self.resolve_topic_name(p("camera_info_topic", graph_names.COLOR_CAMERA_INFO,
                                                           "intrinsics"))
        fixed_pose = p("camera_pose", Parameter.Type.DOUBLE_ARRAY,
                       "camera optical frame in base_frame, x y z qx qy qz qw (use_latest), for a camera whose "
                       "pose nobody publishes on camera_pose_topic; unset: wait for that topic")
        self.camera_pose_topic = self.resolve_topic_name(p(
            "camera_pose_topic", graph_names.CAMERA_POSE,
            "PoseStamped of the optical frame in base_frame (latched; bridges publish it); overrides camera_pose "
            "once received"))
        self.tf_static_topic = self.resolve_topic_name(p(
            "tf_static_topic", graph_names.TF_STATIC,
            "static transforms; a chain base_frame -> camera_frame there is the camera pose (over camera_pose_topic)"))
        self.camera_frame = p("camera_frame", graph_names.CAMERA_COLOR_OPTICAL_FRAME,
                              "the colour image's optical frame, looked up in tf_static_topic")
        self.base_frame = p("base_frame", graph_names.BASE_FRAME, "robot base frame: frame of the keypoint positions")
        p("sync_slop", 0.05, "max colour/depth stamp difference (s)", dynamic=True)
        p("frame_wait", 10.0, "s a detection waits for the camera's first frames and its pose", dynamic=True)
        reliability = p("image_reliability", "reliable",
                        "camera topics' QoS: reliable (realsense2_camera's default) or best_effort")
        self.vlm = p("vlm", "offline", "offline (search every cluster) or openai:<model>: "
                                       "ask the VLM where the task object is in each view")
        base_url = p("base_url", "", "OpenAI-compatible endpoint (default $OPENAI_BASE_URL); "
                                     "the key is read from $OPENAI_API_KEY")
        config = RegistrationConfig(windows=WindowConfig(
            yaw_margin_deg=p("yaw_margin", WindowConfig().yaw_margin_deg,
                             "deg the object may turn beyond the yaws it had across the demos; negative: any yaw"),
            position_margin=p("position_margin", WindowConfig().position_margin,
                              "m the object may stand beyond where it stood across the demos; negative: anywhere")))
        self._detector: KeypointDetector | None = None
        if skill_dir:
            self._detector = KeypointDetector(skill_dir, registration_config=config,
                                              locator=make_locator(self.vlm, base_url or None))
            self._log_skill(skill_dir)
        self._lock = threading.Lock()
        self._colors: deque = deque(maxlen=5)
        self._depths: deque = deque(maxlen=5)
        self._info = None
        self._fixed_camera_pose = (None if fixed_pose is None
                                   else xyz_quaternion_to_matrix(fixed_pose, "parameter camera_pose"))
        self._topic_pose: tuple[np.ndarray, float] | None = None  # (pose, stamp) from camera_pose_topic
        self._tf_pose: tuple[np.ndarray, float] | None = None  # (pose, stamp) of the chain on tf_static_topic
        self._tree = TransformTree()
        self._pose_source = ""  # logged when it changes
        self._waited_for_pose = False
        self.create_subscription(PoseStamped, self.camera_pose_topic, self._on_camera_pose, LATCHED,
                                 callback_group=ReentrantCallbackGroup())
        self.create_subscription(TFMessage, self.tf_static_topic, self._on_tf_static, STATIC_TF_LISTENER,
                                 callback_group=ReentrantCallbackGroup())
        images = camera_qos(reliability)
        sensors = sensor_node(self)  # its own executor: frames keep arriving while a detection waits for them
        for topic, kind, callback in ((self.color_topic, Image, self._on_color),
                                      (self.depth_topic, Image, self._on_depth),
                                      (self.camera_info_topic, CameraInfo, self._on_info)):
            sensors.create_subscription(kind, topic, callback, images)
        self._markers = self.create_publisher(MarkerArray, graph_names.PERCEPTION_MARKERS, LATCHED)
        self._annotated = self.create_publisher(Image, graph_names.PERCEPTION_ANNOTATED, LATCHED)
        self.create_service(DetectKeypoints, graph_names.DETECT_KEYPOINTS, self._detect)

    def _log_skill(self, skill_dir: str) -> None:
        yaws, near = self._detector.admissible, self._detector.near
        window = "any yaw" if yaws is None else \
            f"yaw {np.degrees(yaws.centre):.0f} +- {np.degrees(yaws.half_width):.0f} deg"
        window += ", anywhere" if near is None else \
            f", within {near[1]:.2f} m of ({near[0][0]:.2f}, {near[0][1]:.2f})"
        self.get_logger().info(f"loaded skill '{self._detector.skill.name}' "
                               f"({self._detector.skill.num_keypoints} keypoints) from {skill_dir}, "
                               f"run-time proposals: {self.vlm}, {window}")

    def _on_color(self, msg: Image) -> None:
        with self._lock:
            self._colors.append((time_to_seconds(msg.header.stamp), msg))

    def _on_depth(self, msg: Image) -> None:
        with self._lock:
            self._depths.append((time_to_seconds(msg.header.stamp), msg))

    def _on_info(self, msg: CameraInfo) -> None:
        self._info = msg

    def _on_camera_pose(self, msg: PoseStamped) -> None:
        pose = pose_to_matrix(msg.pose, self.camera_pose_topic)
        with self._lock:
            self._topic_pose = pose, time_to_seconds(msg.header.stamp)
        self._log_pose_source()

    def _on_tf_static(self, msg: TFMessage) -> None:
        transforms = []
        for i, stamped in enumerate(msg.transforms):
            try:
                transforms.append(transform_stamped_to_transform(stamped, f"{self.tf_static_topic}.transforms[{i}]"))
            except MessageFormatError as exc:
                self.get_logger().warning(f"ignored: {exc}")
        with self._lock:
            self._tree.add(transforms)
            found = self._tree.lookup(self.base_frame, self.camera_frame)
            if found is not None:
                self._tf_pose = found.matrix, found.stamp
        self._log_pose_source()

    def _camera_pose(self) -> tuple[np.ndarray, float, str] | None:
        """(pose, stamp, source) of the camera now: the TF chain unless the PoseStamped is newer; None if neither
        has come (the caller falls back to the camera_pose parameter). Call with the lock held."""
        tf, topic = self._tf_pose, self._topic_pose
        if tf is not None and (topic is None or tf[1] >= topic[1]):
            return tf[0], tf[1], f"{self.tf_static_topic} ({self.base_frame} -> {self.camera_frame})"
        if topic is not None:
            return topic[0], topic[1], f"{self.camera_pose_topic} (PoseStamped)"
        return None

    def _log_pose_source(self) -> None:
        with self._lock:
            current = self._camera_pose()
        source = "" if current is None else current[2]
        if source != self._pose_source:
            self._pose_source = source
            self.get_logger().info(f"camera pose from {source}")

    def _latest_pair(self):
        """(colour, depth, camera pose or None): the newest pair whose colour and depth are both stamped no earlier
        than the camera pose (a camera that moved, e.g. the simulator's after a reset, makes older frames belong
        to its old pose), or None."""
        slop = float(self.get_parameter("sync_slop").value)
        with self._lock:
            current = self._camera_pose()
            pose, since = (None, -np.inf) if current is None else current[:2]
            depths = [item for item in self._depths if item[0] >= since]
            for stamp, color in reversed(self._colors):
                if stamp < since:
                    continue
                depth = nearest(depths, stamp, slop)
                if depth is not None:
                    return color, depth[1], pose
        return None

    def _wait_for_frames(self):
        """The latest synchronised colour + depth, waiting up to `frame_wait` s for the first frames and the
        camera pose (a detection asked for right after start-up, before the camera's first frames or the
        bridge's latched pose have arrived)."""
        deadline = time.monotonic() + float(self.get_parameter("frame_wait").value)
        while True:
            pair = self._latest_pair()
            # With a fixed camera_pose the topic still wins when it is published: wait for it once only.
            with self._lock:
                posed = self._camera_pose() is not None
            pose_ready = posed or (self._fixed_camera_pose is not None and self._waited_for_pose)
            if (pair is not None and self._info is not None and pose_ready) or time.monotonic() >= deadline:
                self._waited_for_pose = True
                return pair
            time.sleep(0.05)

    def _detect(self, request, response):
        if self._detector is None:
            response.success, response.message = False, "no skill loaded (set the skill_dir parameter)"
            return response
        if request.skill and request.skill != self._detector.skill.name:
            response.success = False
            response.message = f"skill '{request.skill}' requested but '{self._detector.skill.name}' is loaded"
            return response
        started = time.perf_counter()
        try:
            frame, color_msg, depth_msg, info_msg = self._frame(request)
        except (MessageFormatError, FrameError, LookupError) as exc:
            response.success, response.message = False, str(exc)
            return response
        framed = time.perf_counter()
        try:
            detection = self._detector.detect(frame)
        except ProposalError as exc:
            response.success, response.message = False, f"VLM ({self.vlm}): {exc}"
            return response
        keypoints = self._keypoints(detection, color_msg)
        response.keypoints = keypoint_set_to_msg(keypoints)
        response.unmatched_reasons = [m.reason for m in detection.matches]
        response.success = detection.num_found > 0
        response.depth, response.camera_info = depth_msg, info_msg
        response.camera_pose = matrix_to_pose(frame.T_world_cam, "camera pose")
        self._publish(frame, detection, keypoints, color_msg)
        stages = {"frame": framed - started, **detection.timings,
                  "total": time.perf_counter() - started}
        response.message = (f"{detection.num_found}/{len(detection.matches)} keypoints found "
                            f"(registration score {detection.registration_score:.2f}; ms: "
                            + ", ".join(f"{name} {seconds * 1000:.0f}" for name, seconds in stages.items()) + ")")
        self.get_logger().info(response.message)
        return response

    def _frame(self, request) -> tuple[RGBDFrame, Image, Image, CameraInfo]:
        if request.use_latest:
            pair = self._wait_for_frames()
            with self._lock:
                current = self._camera_pose()
            if pair is None and self._colors and current is not None:
                raise LookupError(f"no colour + depth frame taken since the camera pose on "
                                  f"{current[2]} changed (stamp {current[1]:.3f} s)")
            if pair is None or self._info is None:
                raise LookupError("no synchronised colour + depth + camera_info received yet on "
                                  f"{self.color_topic}, {self.depth_topic}, "
                                  f"{self.camera_info_topic} ({self._frames_received()})")
            color, depth, pose = pair
            info = self._info
            pose = pose if pose is not None else self._fixed_camera_pose
            if pose is None:
                raise LookupError(f"no camera pose: no {self.base_frame} -> {self.camera_frame} on "
                                  f"{self.tf_static_topic}, nothing received on {self.camera_pose_topic} (a "
                                  "bridge publishes both, from the hand-eye calibration) and the camera_pose "
                                  "parameter is not set")
        else:
            color, depth, info = request.color, request.depth, request.camera_info
            pose = pose_to_matrix(request.camera_pose, "camera_pose")
        intrinsics = camera_info_to_intrinsics(info)
        frame = RGBDFrame(color_to_rgb(color), depth_to_metres(depth), intrinsics.matrix, pose, name="request")
        return frame, color, depth, info

    def _frames_received(self) -> str:
        with self._lock:
            received = {"colour": bool(self._colors), "depth": bool(self._depths),
                        "camera_info": self._info is not None}
        return ", ".join(f"{name} {'received' if got else 'none'}" for name, got in received.items())

    def _keypoints(self, detection: Detection, color_msg: Image) -> KeypointSet:
        skill = self._detector.skill
        keypoints = []
        for k, match in enumerate(detection.matches):
            keypoints.append(Keypoint(
                id=k, position=match.position if match.found else np.zeros(3), feature=skill.descriptors[k],
                score=match.score, pixel=match.pixel if match.pixel is not None else (-1, -1), found=match.found))
        return KeypointSet(skill.name, keypoints, frame_id=self.base_frame,
                           camera_frame=str(color_msg.header.frame_id), stamp=color_msg.header.stamp)

    def _publish(self, frame: RGBDFrame, detection: Detection, keypoints: KeypointSet, color_msg: Image) -> None:
        markers = MarkerArray()
        for keypoint in keypoints.keypoints:
            marker = Marker()
            marker.header.frame_id, marker.header.stamp = keypoints.frame_id, color_msg.header.stamp
            marker.ns, marker.id, marker.type = "kalm_keypoints", keypoint.id, Marker.SPHERE
            marker.action = Marker.ADD if keypoint.found else Marker.DELETE
            marker.pose.position.x, marker.pose.position.y, marker.pose.position.z = map(float, keypoint.position)
            marker.pose.orientation.w = 1.0
            marker.scale.x = marker.scale.y = marker.scale.z = 0.015
            marker.color.r, marker.color.g, marker.color.a = 0.1, 0.9, 1.0
            markers.markers.append(marker)
        self._markers.publish(markers)
        image = frame.rgb.copy()
        for keypoint in keypoints.keypoints:
            if keypoint.found and keypoint.pixel[0] >= 0:
                cv2.circle(image, keypoint.pixel, 5, (0, 255, 0), 2)
                cv2.putText(image, str(keypoint.id), (keypoint.pixel[0] + 6, keypoint.pixel[1] - 4),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 255, 0), 1)
        self._annotated.publish(array_to_image(image, "rgb8", color_msg.header.frame_id, color_msg.header.stamp))


def main() -> int:
    return run_node(PerceptionNode)


if __name__ == "__main__":
    sys.exit(main())
