"""The perception node and the distill action server in their own processes, over the graph."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from visualization_msgs.msg import MarkerArray

from kalm_msgs.action import Distill
from kalm_msgs.srv import DetectKeypoints, VerifyKeypoints
from kalm_msgs_py.camera import Intrinsics, intrinsics_to_camera_info
from kalm_msgs_py.image import array_to_image, metres_to_depth_image
from kalm_msgs_py.poses import matrix_to_pose, pose_to_matrix
from kalm_perception.distill import DistillConfig, Distiller
from kalm_perception.geometry import transform_points
from kalm_perception.proposal import Grid
from kalm_perception.segmentation import OfflineSegmenter
from kalm_perception.skill import write_skill
from tests.kalm_perception.demo_bags import write_demo_bags
from tests.kalm_perception.perception_scenes import K, clutter_mask, copy_at, object_pose, orbit, render
from tests.kalm_perception.stub_vlm import StubChat
from tests.kalm_perception.test_distill import REGISTRATION, ScriptedProposer, make_demos
from tests.ros_harness import wait_for

pytestmark = pytest.mark.graph
ROOT = Path(__file__).resolve().parents[2]


def start(module: str, *params: str) -> subprocess.Popen:
    command = [sys.executable, "-m", module, "--ros-args"]
    for param in params:
        command += ["-p", param]
    return subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def stop(process: subprocess.Popen) -> str:
    process.send_signal(signal.SIGINT)
    output, _ = process.communicate(timeout=20)
    assert process.returncode == 0, output
    return output


@pytest.fixture(scope="module")
def skill_dir(tmp_path_factory):
    demos = make_demos()
    distiller = Distiller(ScriptedProposer(), OfflineSegmenter(), DistillConfig(num_candidates=16, num_keypoints=4,
                                                                                 min_keypoints=4, max_rounds=3),
                          registration_config=REGISTRATION)
    result = distiller.run(demos, "open the drawer")
    out = tmp_path_factory.mktemp("skills") / "drawer"
    write_skill(out, "drawer", result, [d.frame for d in demos], Grid(4, 4), np.ones((4, 8), np.float32),
                np.zeros((4, 33), np.float32), {"vlm": "scripted"}, {"registration": REGISTRATION.settings()})
    return out, result.keypoints


def request_for(pose, camera, clutter=()):
    frame, _ = render(camera, pose, name="request", clutter=clutter)
    request = DetectKeypoints.Request(skill="drawer", use_latest=False)
    request.color = array_to_image(frame.rgb, "rgb8", "camera")
    request.depth = metres_to_depth_image(frame.depth, "32FC1", "camera")
    request.camera_info = intrinsics_to_camera_info(Intrinsics(160, 120, K[0, 0], K[1, 1], K[0, 2], K[1, 2]),
                                                    "camera")
    request.camera_pose = matrix_to_pose(camera)
    return request


def test_detection_service_markers_and_errors(ros, skill_dir):
    directory, keypoints = skill_dir
    process = start("kalm_perception.node", f"skill_dir:={directory}", "frame_wait:=2.0")
    try:
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        markers = []
        ros.node.create_subscription(MarkerArray, "/kalm/perception/markers", markers.append, latched)
        pose = object_pose(-60, (0.03, 0.0))
        response = ros.call(DetectKeypoints, "/kalm/detect_keypoints", request_for(pose, orbit(-130, 50)), 60)
        assert response.success, response.message
        truth = transform_points(pose, keypoints)
        found = [k for k in response.keypoints.keypoints if k.found]
        assert len(found) >= 3
        for k in found:
            position = np.array([k.position.x, k.position.y, k.position.z])
            assert np.linalg.norm(position - truth[k.id]) < 0.015
            assert len(k.feature) == 8
        assert len(response.unmatched_reasons) == 4
        assert wait_for(lambda: markers and len(markers[-1].markers) == 4, 10)

        latest = ros.call(DetectKeypoints, "/kalm/detect_keypoints", DetectKeypoints.Request(use_latest=True))
        assert not latest.success and "no synchronised colour + depth + camera_info" in latest.message
        other = ros.call(DetectKeypoints, "/kalm/detect_keypoints", DetectKeypoints.Request(skill="lever"))
        assert not other.success and "'lever' requested but 'drawer' is loaded" in other.message
    finally:
        stop(process)


def test_without_a_camera_subscription_only_requests_with_their_frame_are_answered(ros, skill_dir):
    """camera_subscription:=false (a compute box: the robot PC's executive sends the frames): no camera topic is
    read, a use_latest request is refused naming why, a request with its frame is detected in."""
    directory, keypoints = skill_dir
    pose, camera = object_pose(-60, (0.03, 0.0)), orbit(-130, 50)
    publishers = CameraPublishers(ros, request_for(pose, camera))
    process = start("kalm_perception.node", f"skill_dir:={directory}", "camera_subscription:=false")
    try:
        latest = ros.call(DetectKeypoints, "/kalm/detect_keypoints", DetectKeypoints.Request(use_latest=True), 60,
                          appear_timeout=30)
        assert not latest.success and "this node reads no camera (camera_subscription is false)" in latest.message
        # its service is up, so are its subscriptions had it made any (they come first)
        assert not any(p.get_subscription_count() for p in publishers.images.values())
        response = ros.call(DetectKeypoints, "/kalm/detect_keypoints", request_for(pose, camera), 60)
        assert response.success, response.message
        assert_found_near(response, transform_points(pose, keypoints))
    finally:
        stop(process)


def assert_found_near(response, truth: np.ndarray) -> None:
    """At least 3 keypoints found, each within 1.5 cm of the truth."""
    found = [k for k in response.keypoints.keypoints if k.found]
    assert len(found) >= 3
    for k in found:
        assert np.linalg.norm([k.position.x, k.position.y, k.position.z] - truth[k.id]) < 0.015


class CameraPublishers:
    """The camera's colour, depth and camera_info publishers and the bridge's latched camera pose, in `ros`."""

    def __init__(self, ros, frame):
        from geometry_msgs.msg import PoseStamped
        from sensor_msgs.msg import CameraInfo, Image

        from kalm_runtime.qos import camera_qos

        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.frame = frame
        self.images = {name: ros.node.create_publisher(kind, topic, camera_qos()) for name, kind, topic in (
            ("color", Image, "/camera/camera/color/image_raw"),
            ("depth", Image, "/camera/camera/aligned_depth_to_color/image_raw"),
            ("info", CameraInfo, "/camera/camera/color/camera_info"))}
        self.pose = ros.node.create_publisher(PoseStamped, "/camera/camera/pose", latched)

    def subscribed(self, with_pose: bool = True) -> bool:
        publishers = [*self.images.values(), *([self.pose] if with_pose else [])]
        return all(p.get_subscription_count() for p in publishers)

    def publish_frame(self, stamp: float) -> None:
        from kalm_msgs_py.stamps import make_header

        for name, msg in (("color", self.frame.color), ("depth", self.frame.depth), ("info", self.frame.camera_info)):
            msg.header = make_header("camera", stamp)
            self.images[name].publish(msg)

    def publish_pose(self, stamp: float) -> None:
        from geometry_msgs.msg import PoseStamped

        from kalm_msgs_py.stamps import make_header

        self.pose.publish(PoseStamped(header=make_header("base", stamp), pose=self.frame.camera_pose))


def test_latest_frame_must_be_newer_than_the_camera_pose(ros, skill_dir):
    """A camera that moved (the simulator's after a reset) makes older frames useless: they are not detected in."""
    directory, keypoints = skill_dir
    process = start("kalm_perception.node", f"skill_dir:={directory}", "frame_wait:=1.0")
    try:
        pose, camera = object_pose(-60, (0.03, 0.0)), orbit(-130, 50)
        publishers = CameraPublishers(ros, request_for(pose, camera))
        assert wait_for(publishers.subscribed, 30)
        publishers.publish_frame(1.0)
        publishers.publish_pose(2.0)
        latest = DetectKeypoints.Request(skill="drawer", use_latest=True)
        stale = ros.call(DetectKeypoints, "/kalm/detect_keypoints", latest, 60, appear_timeout=30)
        assert not stale.success and "no colour + depth frame taken since the camera pose" in stale.message
        publishers.publish_frame(3.0)
        response = ros.call(DetectKeypoints, "/kalm/detect_keypoints", latest, 60)
        assert response.success, response.message
        assert_found_near(response, transform_points(pose, keypoints))
        # The answer carries the frame it was found in (the executive's collision scene): the one stamped 3.0 s.
        assert response.depth.header.stamp.sec == 3
        assert bytes(response.depth.data) == bytes(publishers.frame.depth.data)
        assert response.camera_info.k[0] == publishers.frame.camera_info.k[0]
        assert np.allclose(pose_to_matrix(response.camera_pose), camera, atol=1e-6)
    finally:
        stop(process)


def test_verify_keypoints_says_whether_the_object_is_still_where_a_detection_put_it(ros, skill_dir):
    """kalm/verify_keypoints in the latest frame: in place after the detection, moved once the camera shows the
    object elsewhere; another skill's request and an answer with too few keypoints are refused naming why."""
    directory, _ = skill_dir
    process = start("kalm_perception.node", f"skill_dir:={directory}", "frame_wait:=1.0")
    try:
        pose, camera = object_pose(-60, (0.03, 0.0)), orbit(-130, 50)
        publishers = CameraPublishers(ros, request_for(pose, camera))
        assert wait_for(publishers.subscribed, 30)
        publishers.publish_pose(1.0)
        publishers.publish_frame(2.0)
        detected = ros.call(DetectKeypoints, "/kalm/detect_keypoints",
                            DetectKeypoints.Request(skill="drawer", use_latest=True), 60, appear_timeout=30)
        assert detected.success, detected.message
        request = VerifyKeypoints.Request(skill="drawer", keypoints=detected.keypoints)
        placed = ros.call(VerifyKeypoints, "/kalm/verify_keypoints", request, 30)
        assert placed.success and placed.verdict == "in place" and placed.support > 0.8, placed.message
        publishers.frame = request_for(object_pose(-40, (0.11, 0.0)), camera)
        publishers.publish_frame(3.0)
        assert wait_for(lambda: ros.call(VerifyKeypoints, "/kalm/verify_keypoints", request, 30).verdict == "moved",
                        20)
        other = ros.call(VerifyKeypoints, "/kalm/verify_keypoints",
                         VerifyKeypoints.Request(skill="lever", keypoints=detected.keypoints), 30)
        assert not other.success and "'lever' requested but 'drawer' is loaded" in other.message
        thin = VerifyKeypoints.Request(skill="drawer", keypoints=detected.keypoints)
        for keypoint in thin.keypoints.keypoints[1:]:
            keypoint.found = False
        refused = ros.call(VerifyKeypoints, "/kalm/verify_keypoints", thin, 30)
        assert not refused.success and "the object's pose needs at least 3" in refused.message
    finally:
        stop(process)


def test_latest_frame_takes_its_pose_from_the_topic_or_the_camera_pose_parameter(ros, skill_dir):
    """Frames with no pose on the topic and no camera_pose parameter are an error naming both, never a detection
    in a made-up camera pose; with the parameter set they are detected in."""
    from scipy.spatial.transform import Rotation

    directory, keypoints = skill_dir
    pose, camera = object_pose(-60, (0.03, 0.0)), orbit(-130, 50)
    publishers = CameraPublishers(ros, request_for(pose, camera))
    latest = DetectKeypoints.Request(skill="drawer", use_latest=True)
    process = start("kalm_perception.node", f"skill_dir:={directory}", "frame_wait:=1.0")
    try:
        assert wait_for(lambda: publishers.subscribed(with_pose=False), 30)
        publishers.publish_frame(1.0)
        unposed = ros.call(DetectKeypoints, "/kalm/detect_keypoints", latest, 60, appear_timeout=30)
        assert not unposed.success
        assert "no camera pose" in unposed.message and "/camera/camera/pose" in unposed.message
        assert "camera_pose parameter is not set" in unposed.message
    finally:
        stop(process)
    fixed = [*camera[:3, 3], *Rotation.from_matrix(camera[:3, :3]).as_quat()]
    process = start("kalm_perception.node", f"skill_dir:={directory}", "frame_wait:=1.0",
                    f"camera_pose:=[{', '.join(f'{v:.9f}' for v in fixed)}]")
    try:
        assert wait_for(lambda: publishers.subscribed(with_pose=False), 30)
        publishers.publish_frame(2.0)
        response = ros.call(DetectKeypoints, "/kalm/detect_keypoints", latest, 60, appear_timeout=30)
        assert response.success, response.message
        assert_found_near(response, transform_points(pose, keypoints))
    finally:
        stop(process)


def test_latest_frame_takes_its_pose_from_tf_static_when_it_carries_the_camera(ros, skill_dir):
    """The PoseStamped serves while /tf_static has no base -> camera_color_optical_frame; once it has (here, as on a
    real cell: a calibration's base -> camera_link and realsense2_camera's camera_link -> optical frames, from two
    publishers), TF wins over a PoseStamped of the same stamp, and the log says which source is used."""
    import time

    from tf2_msgs.msg import TFMessage

    from kalm_msgs_py.frames import camera_transforms
    from kalm_msgs_py.stamps import make_header
    from kalm_msgs_py.tf import transforms_to_tf_message
    from kalm_runtime.qos import STATIC_TF_PUBLISHER

    directory, keypoints = skill_dir
    pose, camera = object_pose(-60, (0.03, 0.0)), orbit(-130, 50)
    publishers = CameraPublishers(ros, request_for(pose, camera))
    calibration, driver = (ros.node.create_publisher(TFMessage, "/tf_static", STATIC_TF_PUBLISHER) for _ in range(2))
    latest = DetectKeypoints.Request(skill="drawer", use_latest=True)
    process = start("kalm_perception.node", f"skill_dir:={directory}", "frame_wait:=5.0")
    try:
        assert wait_for(lambda: publishers.subscribed() and calibration.get_subscription_count() > 0, 30)
        publishers.publish_pose(1.0)
        publishers.publish_frame(1.5)
        response = ros.call(DetectKeypoints, "/kalm/detect_keypoints", latest, 60, appear_timeout=30)
        assert response.success, response.message
        assert np.allclose(pose_to_matrix(response.camera_pose), camera, atol=1e-6)

        wrong = orbit(-100, 40)  # a PoseStamped that disagrees: TF must win the tie
        publishers.pose.publish(PoseStamped(header=make_header("base", 2.0), pose=matrix_to_pose(wrong)))
        tree = camera_transforms(camera, "base", stamp=2.0)
        calibration.publish(transforms_to_tf_message(tree[:1]))  # base -> camera_link
        driver.publish(transforms_to_tf_message(tree[1:]))  # camera_link -> ... -> optical frames
        time.sleep(1.0)
        publishers.publish_frame(3.0)
        response = ros.call(DetectKeypoints, "/kalm/detect_keypoints", latest, 60)
        assert response.success, response.message
        assert np.allclose(pose_to_matrix(response.camera_pose), camera, atol=1e-6)
        assert_found_near(response, transform_points(pose, keypoints))
    finally:
        output = stop(process)
    assert "camera pose from /camera/camera/pose (PoseStamped)" in output
    assert "camera pose from /tf_static (base -> camera_color_optical_frame)" in output


def test_a_malformed_camera_pose_parameter_stops_the_node_naming_it(skill_dir):
    directory, _ = skill_dir
    process = start("kalm_perception.node", f"skill_dir:={directory}", "camera_pose:=[1.0, 2.0]")
    output, _ = process.communicate(timeout=60)
    assert process.returncode != 0
    assert "camera_pose" in output and "7 finite numbers" in output and "Traceback" not in output


def test_detection_asks_the_configured_vlm_and_names_it_when_it_fails(ros, skill_dir, stub, monkeypatch):
    directory, keypoints = skill_dir
    monkeypatch.setenv("OPENAI_API_KEY", "sk-node-key")
    pose, copy_xy = object_pose(30, (-0.05, -0.16)), (0.05, 0.16)
    camera = orbit(-20, 50, distance=1.0)
    frame, local = render(camera, pose, clutter=copy_at(copy_xy))
    v, u = np.nonzero(clutter_mask(frame, local))
    cells = sorted({Grid().cell_of(frame.shape, (a, b)) for a, b in zip(u, v, strict=True)})  # the node's grid
    StubChat.replies = ['The copy.\n```json\n{"object": "drawer", "cells": ' + json.dumps(cells) + '}\n```',
                        500, 500, 500]
    process = start("kalm_perception.node", f"skill_dir:={directory}", "vlm:=openai:stub-vlm",
                    f"base_url:={stub}")
    try:
        request = request_for(pose, camera, copy_at(copy_xy))
        response = ros.call(DetectKeypoints, "/kalm/detect_keypoints", request, 60)
        assert response.success, response.message
        found = [k for k in response.keypoints.keypoints if k.found]
        truth = keypoints + [*copy_xy, 0.0]  # on the copy the VLM named, not on the object it would register
        assert len(found) >= 3 and all(np.linalg.norm([k.position.x - truth[k.id][0], k.position.y - truth[k.id][1],
                                                       k.position.z - truth[k.id][2]]) < 0.015 for k in found)
        assert StubChat.requests[0]["auth"] == "Bearer sk-node-key"
        failed = ros.call(DetectKeypoints, "/kalm/detect_keypoints", request, 60)
        assert not failed.success and failed.message.startswith("VLM (openai:stub-vlm)")
        assert "HTTP 500" in failed.message
    finally:
        output = stop(process)
    assert "sk-node-key" not in output
    bad = start("kalm_perception.node", f"skill_dir:={directory}", "vlm:=gpt")
    output, _ = bad.communicate(timeout=60)
    assert bad.returncode == 2 and "unknown proposal backend 'gpt'" in output and "Traceback" not in output


def test_distill_action_feedback_result_and_cancel(ros, tmp_path):
    from action_msgs.msg import GoalStatus

    bags = tmp_path / "demos"
    write_demo_bags(bags)
    process = start("kalm_perception.distill_node", "ee_pose_topic:=/ee_pose")
    try:
        client = ros.action_client(Distill, "/kalm/distill")
        assert client.wait_for_server(timeout_sec=30)
        feedback = []
        goal = Distill.Goal(task="open the drawer", demo_paths=[str(bags)], skill_name="drawer",
                            output_dir=str(tmp_path / "skills" / "drawer"))
        handle = client.send_goal_and_wait(goal, 30, feedback_callback=lambda f: feedback.append(f.feedback))
        assert handle is not None, "the distill goal was rejected"
        result_future = handle.get_result_async()
        assert wait_for(result_future.done, 180)
        result = result_future.result().result
        assert result.success, result.message
        assert result.num_keypoints == 8 and Path(result.report_path).is_file()
        stages = [f.stage for f in feedback]
        assert stages[0] == "load_demos" and "verify" in stages and stages[-1] == "write"
        progress = [f.progress for f in feedback]
        assert progress == sorted(progress) and progress[-1] == pytest.approx(1.0)

        feedback.clear()
        goal.output_dir = str(tmp_path / "skills" / "drawer_again")  # a fresh folder: the first is not replaced
        handle = client.send_goal_and_wait(goal, 30, feedback_callback=lambda f: feedback.append(f.feedback))
        assert handle is not None, "the distill goal was rejected"
        assert wait_for(lambda: any(f.stage == "verify" for f in feedback), 120)
        handle.cancel_goal_async()
        result_future = handle.get_result_async()
        assert wait_for(result_future.done, 120)
        assert result_future.result().status == GoalStatus.STATUS_CANCELED
        assert "cancelled during" in result_future.result().result.message

        assert client.send_goal_and_wait(Distill.Goal(task="", demo_paths=[str(bags)], skill_name="x"), 30) is None
    finally:
        stop(process)
