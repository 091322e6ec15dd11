"""The camera as a node reads it: colour, aligned depth and camera_info paired by approximate time, and the camera
pose. Perception reads it to detect in "the latest frame"; an executive on the robot PC reads it to send the frame
it wants detected in the request (`send_frames`), so that only that frame crosses the link to a compute box.

Subscribes colour, aligned depth and camera_info (sensor-data QoS) on the node's sensor node (its own executor:
frames keep arriving while a caller waits for them) and pairs them by approximate time (nearest stamps within
`sync_slop`; message_filters is not available from pip). The camera pose comes from /tf_static when it carries a
chain `base_frame` -> `camera_frame` (the sim bridge publishes one; realsense2_camera's camera_link -> optical
frames plus a base -> camera_link calibration make one too), else from the PoseStamped on camera/camera/pose, else
from the `camera_pose` parameter (a static, calibrated camera that nobody publishes). A PoseStamped newer than the
TF chain wins (a camera that just moved, whose /tf_static is still on its way). The node logs which source it uses
whenever that changes. tf2_ros has no pip wheel, so /tf_static is subscribed directly and chains are composed by
kalm_msgs_py.frames.TransformTree.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass
from functools import partial

import numpy as np
from geometry_msgs.msg import PoseStamped
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image
from tf2_msgs.msg import TFMessage

from kalm_msgs_py.errors import MessageFormatError
from kalm_msgs_py.frames import TransformTree
from kalm_msgs_py.poses import pose_to_matrix, xyz_quaternion_to_matrix
from kalm_msgs_py.stamps import time_to_seconds
from kalm_msgs_py.tf import transform_stamped_to_transform
from kalm_runtime import graph_names
from kalm_runtime.node_runtime import declare, sensor_node
from kalm_runtime.qos import LATCHED, STATIC_TF_LISTENER, camera_qos


def nearest(buffer: deque, stamp: float, slop: float):
    """The buffered (stamp, msg) nearest `stamp` within `slop` seconds, or None."""
    best = min(buffer, key=lambda item: abs(item[0] - stamp), default=None)
    return best if best is not None and abs(best[0] - stamp) <= slop else None


@dataclass(frozen=True)
class CameraFrame:
    """One synchronised frame as received, and the camera pose (4x4, camera optical frame in base_frame)."""

    color: Image
    depth: Image
    camera_info: CameraInfo
    pose: np.ndarray


class CameraFeed:
    """The camera topics of `node` (parameters declared on it: color_topic, depth_topic, camera_info_topic,
    camera_pose, camera_pose_topic, tf_static_topic, camera_frame, base_frame, sync_slop, frame_wait,
    image_reliability). `latest()` is the newest synchronised frame with its pose, or a LookupError saying what is
    missing."""

    def __init__(self, node: Node) -> None:
        self.node = node
        p = partial(declare, node)
        # Resolved here (namespace and remaps): the sensor node that subscribes takes no remaps of its own.
        self.color_topic = node.resolve_topic_name(p("color_topic", graph_names.COLOR_IMAGE, "colour image"))
        self.depth_topic = node.resolve_topic_name(p("depth_topic", graph_names.ALIGNED_DEPTH,
                                                     "depth aligned to colour (16UC1 mm or 32FC1 m)"))
        self.camera_info_topic = node.resolve_topic_name(p("camera_info_topic", graph_names.COLOR_CAMERA_INFO,
                                                           "intrinsics"))
        fixed_pose = p("camera_pose", Parameter.Type.DOUBLE_ARRAY,
                       "camera optical frame in base_frame, x y z qx qy qz qw, for a camera whose pose nobody "
                       "publishes on camera_pose_topic; unset: wait for that topic")
        self.camera_pose_topic = node.resolve_topic_name(p(
            "camera_pose_topic", graph_names.CAMERA_POSE,
            "PoseStamped of the optical frame in base_frame (latched; bridges publish it); overrides camera_pose "
            "once received"))
        self.tf_static_topic = node.resolve_topic_name(p(
            "tf_static_topic", graph_names.TF_STATIC,
            "static transforms; a chain base_frame -> camera_frame there is the camera pose (over camera_pose_topic)"))
        self.camera_frame = p("camera_frame", graph_names.CAMERA_COLOR_OPTICAL_FRAME,
                              "the colour image's optical frame, looked up in tf_static_topic")
        self.base_frame = p("base_frame", graph_names.BASE_FRAME, "robot base frame: frame of the keypoint positions")
        p("sync_slop", 0.05, "max colour/depth stamp difference (s)", dynamic=True)
        p("frame_wait", 10.0, "s a detection waits for the camera's first frames and its pose", dynamic=True)
        reliability = p("image_reliability", "reliable",
                        "camera topics' QoS: reliable (realsense2_camera's default) or best_effort")
        self._lock = threading.Lock()
        self._colors: deque = deque(maxlen=5)
        self._depths: deque = deque(maxlen=5)
        self._info = None
        self._fixed_pose = None if fixed_pose is None else xyz_quaternion_to_matrix(fixed_pose, "parameter camera_pose")
        self._topic_pose: tuple[np.ndarray, float] | None = None  # (pose, stamp) from camera_pose_topic
        self._tf_pose: tuple[np.ndarray, float] | None = None  # (pose, stamp) of the chain on tf_static_topic
        self._tree = TransformTree()
        self._pose_source = ""  # logged when it changes
        self._waited_for_pose = False
        node.create_subscription(PoseStamped, self.camera_pose_topic, self._on_camera_pose, LATCHED,
                                 callback_group=ReentrantCallbackGroup())
        node.create_subscription(TFMessage, self.tf_static_topic, self._on_tf_static, STATIC_TF_LISTENER,
                                 callback_group=ReentrantCallbackGroup())
        images = camera_qos(reliability)
        sensors = sensor_node(node)
        for topic, kind, callback in ((self.color_topic, Image, partial(self._on_image, self._colors)),
                                      (self.depth_topic, Image, partial(self._on_image, self._depths)),
                                      (self.camera_info_topic, CameraInfo, self._on_info)):
            sensors.create_subscription(kind, topic, callback, images)

    def _on_image(self, buffer: deque, msg: Image) -> None:
        with self._lock:
            buffer.append((time_to_seconds(msg.header.stamp), msg))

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
                self.node.get_logger().warning(f"ignored: {exc}")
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
            self.node.get_logger().info(f"camera pose from {source}")

    def _latest_pair(self):
        """(colour, depth, camera pose or None): the newest pair whose colour and depth are both stamped no earlier
        than the camera pose (a camera that moved, e.g. the simulator's after a reset, makes older frames belong
        to its old pose), or None."""
        slop = float(self.node.get_parameter("sync_slop").value)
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

    def _wait_for_frames(self, stop=lambda: False):
        """The latest synchronised colour + depth, waiting up to `frame_wait` s (or until `stop()`) for the first
        frames and the camera pose (a detection asked for right after start-up, before the camera's first frames
        or the bridge's latched pose have arrived)."""
        deadline = time.monotonic() + float(self.node.get_parameter("frame_wait").value)
        while True:
            pair = self._latest_pair()
            # With a fixed camera_pose the topic still wins when it is published: wait for it once only.
            with self._lock:
                posed = self._camera_pose() is not None
            pose_ready = posed or (self._fixed_pose is not None and self._waited_for_pose)
            if (pair is not None and self._info is not None and pose_ready) or time.monotonic() >= deadline \
                    or stop():
                self._waited_for_pose = True
                return pair
            time.sleep(0.05)

    def latest(self, stop=lambda: False) -> CameraFrame:
        """The newest synchronised frame and its pose, waiting up to `frame_wait` s; LookupError naming what is
        missing (topics, pose sources)."""
        pair = self._wait_for_frames(stop)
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
        pose = pose if pose is not None else self._fixed_pose
        if pose is None:
            raise LookupError(f"no camera pose: no {self.base_frame} -> {self.camera_frame} on "
                              f"{self.tf_static_topic}, nothing received on {self.camera_pose_topic} (a "
                              "bridge publishes both, from the hand-eye calibration) and the camera_pose "
                              "parameter is not set")
        return CameraFrame(color, depth, self._info, pose)

    def _frames_received(self) -> str:
        with self._lock:
            received = {"colour": bool(self._colors), "depth": bool(self._depths),
                        "camera_info": self._info is not None}
        return ", ".join(f"{name} {'received' if got else 'none'}" for name, got in received.items())
