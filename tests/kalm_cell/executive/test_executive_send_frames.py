"""The executive with `send_frames:=true` (a robot PC whose perception runs on another machine): it reads the camera
itself and sends the frame to detect in with the request; the stand-in perception refuses a request without one.
Without a camera the trial fails at detect naming the topics; with one it gets past detect."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import CameraInfo, Image

from kalm_msgs.action import RunSkill
from kalm_msgs_py.camera import Intrinsics, intrinsics_to_camera_info
from kalm_msgs_py.image import array_to_image, metres_to_depth_image
from kalm_msgs_py.poses import matrix_to_pose
from kalm_msgs_py.stamps import make_header
from kalm_runtime.qos import LATCHED, camera_qos
from tests.processes import node_command, running_graph
from tests.ros_harness import wait_for

pytestmark = pytest.mark.graph
STANDINS = [sys.executable, "-m", "tests.kalm_cell.executive.standins"]
CAMERA = {"color": (Image, "/camera/camera/color/image_raw"),
          "depth": (Image, "/camera/camera/aligned_depth_to_color/image_raw"),
          "info": (CameraInfo, "/camera/camera/color/camera_info")}


@pytest.fixture(scope="module")
def graph(graph_domain):
    commands = {
        "perception": [*STANDINS, "perception", "--ros-args", "-p", "require_frame:=true"],
        "policy": [*STANDINS, "policy"],
        "executive": node_command("kalm_executive", "-p", "send_frames:=true", "-p", "frame_wait:=1.5",
                                  "-p", "joint_state_wait:=1.0", "-p", "service_wait:=2.0", "-p", "candidates:=2"),
    }
    with running_graph(graph_domain, commands, services=[
        "/kalm/detect_keypoints", "/kalm/sample_trajectories", "/kalm/run_skill/_action/send_goal"]) as processes:
        yield processes


def _trial(ros, feedback: list) -> RunSkill.Result:
    client = ros.action_client(RunSkill, "/kalm/run_skill")
    assert client.wait_for_server(timeout_sec=30), "executive not up"
    handle = client.send_goal_and_wait(RunSkill.Goal(skill="test-skill", trials=1, dry_run=True), 30,
                                       feedback_callback=lambda f: feedback.append(f.feedback))
    assert handle is not None, "the executive rejected the goal"
    result = handle.get_result_async()
    assert wait_for(result.done, 30)
    return result.result().result


def test_without_a_camera_the_trial_fails_at_detect_naming_the_topics(graph, ros_module):
    feedback = []
    reason = _trial(ros_module, feedback).reason
    assert reason.startswith("detect: camera (send_frames): no synchronised colour + depth + camera_info"), reason
    assert CAMERA["color"][1] in reason and "colour none" in reason, reason
    assert not any(f.stage == "sample" for f in feedback)


def test_the_frame_read_here_goes_with_the_request(graph, ros_module):
    node = ros_module.node
    publishers = {name: node.create_publisher(kind, topic, camera_qos()) for name, (kind, topic) in CAMERA.items()}
    pose = node.create_publisher(PoseStamped, "/camera/camera/pose", LATCHED)
    assert wait_for(lambda: all(p.get_subscription_count() for p in (*publishers.values(), pose)), 30), \
        "the executive does not read the camera"
    camera = np.eye(4)
    camera[:3, 3] = (0.5, 0.0, 1.0)
    pose.publish(PoseStamped(header=make_header("base", 1.0), pose=matrix_to_pose(camera)))
    frame = {"color": array_to_image(np.zeros((48, 64, 3), np.uint8), "rgb8", "camera", 2.0),
             "depth": metres_to_depth_image(np.ones((48, 64), np.float32), "32FC1", "camera", 2.0),
             "info": intrinsics_to_camera_info(Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0), "camera", 2.0)}
    for name, msg in frame.items():
        publishers[name].publish(msg)
    feedback = []
    reason = _trial(ros_module, feedback).reason
    # the stand-in answered (it refuses a request without a frame): the trial went on to the policy and the
    # planner, which is not running here
    assert any(f.stage == "sample" for f in feedback), reason
    assert not reason.startswith("detect"), reason
