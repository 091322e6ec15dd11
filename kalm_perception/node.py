"""kalm_perception: serves kalm/detect_keypoints for a loaded skill; publishes markers and an annotated image.

A request carries its frame (colour, depth, camera_info, camera pose), or sets `use_latest`: then the node's
camera feed (kalm_runtime.camera_feed: its topics, the frame pairing and where the camera pose comes from) gives
the newest synchronised frame. `camera_subscription:=false` subscribes no camera topic at all: every request must
carry its frame (a compute box whose robot PC's executive sends the frames it wants detected in, `send_frames`,
so that the camera stream never crosses the link).

kalm/verify_keypoints (VerifyKeypoints) answers, in a few ms and from the latest frame, whether the object still
stands where a detection's keypoints put it (depth only; `KeypointDetector.verify`): the executive's watch asks it
while the arm moves, between its full re-detections. A node without a camera subscription answers it with a
failure (there is no latest frame).
"""

from __future__ import annotations

import sys
import time
from functools import partial

import cv2
import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image
from visualization_msgs.msg import Marker, MarkerArray

from kalm_msgs.srv import DetectKeypoints, VerifyKeypoints
from kalm_msgs_py.camera import camera_info_to_intrinsics
from kalm_msgs_py.errors import MessageFormatError
from kalm_msgs_py.image import array_to_image, color_to_rgb, depth_to_metres
from kalm_msgs_py.kalm_types import Keypoint, KeypointSet, keypoint_set_to_msg, msg_to_keypoint_set
from kalm_msgs_py.poses import matrix_to_pose, pose_to_matrix
from kalm_perception.detect import Detection, KeypointDetector
from kalm_perception.geometry import FrameError, RGBDFrame
from kalm_perception.proposal import ProposalError, make_locator
from kalm_perception.registration.config import RegistrationConfig, WindowConfig
from kalm_runtime import graph_names
from kalm_runtime.camera_feed import CameraFeed
from kalm_runtime.node_runtime import declare, run_node
from kalm_runtime.qos import LATCHED

LATEST_FRAME = DetectKeypoints.Request(use_latest=True)  # what verify reads: the node's latest frame


class PerceptionNode(Node):
    def __init__(self) -> None:
        super().__init__("kalm_perception")
        p = partial(declare, self)
        skill_dir = p("skill_dir", "", "skill directory written by `kalm distill`")
        subscribe = p("camera_subscription", True,
                      "read the camera topics (use_latest requests); false: every request carries its frame")
        self.camera = CameraFeed(self) if subscribe else None
        self.base_frame = self.camera.base_frame if self.camera else p(
            "base_frame", graph_names.BASE_FRAME, "robot base frame: frame of the keypoint positions")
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
        self._markers = self.create_publisher(MarkerArray, graph_names.PERCEPTION_MARKERS, LATCHED)
        self._annotated = self.create_publisher(Image, graph_names.PERCEPTION_ANNOTATED, LATCHED)
        self.create_service(DetectKeypoints, graph_names.DETECT_KEYPOINTS, self._detect)
        # its own callback group: a check answers in ms while a detection (in the default group) takes its time
        self.create_service(VerifyKeypoints, graph_names.VERIFY_KEYPOINTS, self._verify,
                            callback_group=MutuallyExclusiveCallbackGroup())

    def _log_skill(self, skill_dir: str) -> None:
        yaws, near = self._detector.admissible, self._detector.near
        window = "any yaw" if yaws is None else \
            f"yaw {np.degrees(yaws.centre):.0f} +- {np.degrees(yaws.half_width):.0f} deg"
        window += ", anywhere" if near is None else \
            f", within {near[1]:.2f} m of ({near[0][0]:.2f}, {near[0][1]:.2f})"
        self.get_logger().info(f"loaded skill '{self._detector.skill.name}' "
                               f"({self._detector.skill.num_keypoints} keypoints) from {skill_dir}, "
                               f"run-time proposals: {self.vlm}, {window}")

    def _refusal(self, skill: str) -> str:
        """Why a request for `skill` cannot be served ('' when it can)."""
        if self._detector is None:
            return "no skill loaded (set the skill_dir parameter)"
        if skill and skill != self._detector.skill.name:
            return f"skill '{skill}' requested but '{self._detector.skill.name}' is loaded"
        return ""

    def _verify(self, request, response):
        """kalm/verify_keypoints: is the object still where the request's keypoints put it (latest frame)?"""
        response.success, response.message = False, self._refusal(request.skill)
        if response.message:
            return response
        try:
            keypoints = msg_to_keypoint_set(request.keypoints)
            if keypoints.frame_id not in ("", self.base_frame):
                raise ValueError(f"keypoints: frame '{keypoints.frame_id}', not the base frame '{self.base_frame}'")
            frame = self._frame(LATEST_FRAME)[0]
            found = np.array([k.found for k in keypoints.keypoints], dtype=bool)
            placement = self._detector.verify(frame, keypoints.positions(), found)
        except (MessageFormatError, FrameError, LookupError, ValueError) as exc:
            response.message = str(exc)
            return response
        response.success, response.message, response.verdict = True, placement.reason, placement.verdict
        response.support, response.visible = placement.support, placement.visible
        return response

    def _detect(self, request, response):
        response.success, response.message = False, self._refusal(request.skill)
        if response.message:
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
            if self.camera is None:
                raise LookupError("use_latest: this node reads no camera (camera_subscription is false): send the "
                                  "frame in the request (the executive's send_frames)")
            latest = self.camera.latest()
            color, depth, info, pose = latest.color, latest.depth, latest.camera_info, latest.pose
        else:
            color, depth, info = request.color, request.depth, request.camera_info
            pose = pose_to_matrix(request.camera_pose, "camera_pose")
        intrinsics = camera_info_to_intrinsics(info)
        frame = RGBDFrame(color_to_rgb(color), depth_to_metres(depth), intrinsics.matrix, pose, name="request")
        return frame, color, depth, info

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
