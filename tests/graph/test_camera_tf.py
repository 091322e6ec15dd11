"""The sim cell's camera calibration is on /tf_static (base -> camera_link -> ... -> camera_color_optical_frame,
realsense2_camera's tree) with the pose of the PoseStamped on /camera/camera/pose, for a subscriber that joins late;
after a reset that moves the camera, a new late joiner gets the new pose. The bridge is its own process."""

from __future__ import annotations

import time

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from tf2_msgs.msg import TFMessage

from benchmarks.stop_latency import SIM_BRIDGE
from kalm_msgs.srv import ResetCell
from kalm_msgs_py.frames import TransformTree
from kalm_msgs_py.poses import pose_to_matrix
from kalm_msgs_py.stamps import time_to_seconds
from kalm_msgs_py.tf import tf_message_to_transforms
from kalm_runtime.qos import STATIC_TF_LISTENER
from tests.processes import start_process, stop_process, wait_for_graph
from tests.ros_harness import RosHarness, wait_for

pytestmark = pytest.mark.graph
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
CAMERA_FRAMES = ("camera_link", "camera_color_frame", "camera_color_optical_frame", "camera_depth_frame",
                 "camera_depth_optical_frame")


@pytest.fixture(scope="module")
def bridge(graph_domain):
    process = start_process(SIM_BRIDGE, graph_domain)
    wait_for_graph(graph_domain, {"sim_bridge": process}, ["/kalm/sim/reset"])
    late_joiner(graph_domain)  # the bridge has published its camera: every later subscriber joins late
    yield process
    output = stop_process(process)
    assert process.returncode == 0, output


def late_joiner(domain: int) -> tuple[np.ndarray, float, TransformTree]:
    """A new node's first PoseStamped (pose, stamp) and the /tf_static tree it is handed on joining."""
    harness = RosHarness("camera_tf_late_joiner", domain_id=domain)
    try:
        poses: list[PoseStamped] = []
        tfs: list[TFMessage] = []
        harness.node.create_subscription(PoseStamped, "/camera/camera/pose", poses.append, LATCHED)
        harness.node.create_subscription(TFMessage, "/tf_static", tfs.append, STATIC_TF_LISTENER)
        assert wait_for(lambda: poses and tfs, 30), f"late joiner got {len(poses)} poses, {len(tfs)} tf_static"
        tree = TransformTree()
        for msg in tfs:
            tree.add(tf_message_to_transforms(msg, "/tf_static"))
        return pose_to_matrix(poses[-1].pose), time_to_seconds(poses[-1].header.stamp), tree
    finally:
        harness.close()


def camera_in_base(tree: TransformTree, stamp: float) -> np.ndarray:
    assert set(CAMERA_FRAMES) <= tree.frames, tree.frames
    link = tree.lookup("base", "camera_link")
    assert link is not None and link.stamp == pytest.approx(stamp)  # stamped like the PoseStamped
    optical = tree.lookup("base", "camera_color_optical_frame")
    depth = tree.lookup("base", "camera_depth_optical_frame")
    assert np.allclose(depth.matrix, optical.matrix, atol=1e-9)  # one rendered camera: aligned depth
    assert np.allclose(link.matrix[:3, 0], optical.matrix[:3, 2], atol=1e-9)  # REP 103: body x = optical z
    return optical.matrix


def test_a_late_subscriber_gets_the_camera_on_tf_static_as_on_the_pose_topic(bridge, graph_domain):
    pose, stamp, tree = late_joiner(graph_domain)
    assert np.allclose(camera_in_base(tree, stamp), pose, atol=1e-6)

    probe = RosHarness("camera_tf_reset", domain_id=graph_domain)
    try:
        answer = probe.call(ResetCell, "/kalm/sim/reset", ResetCell.Request(seed=7), timeout=60)
        assert answer.success, answer.message
    finally:
        probe.close()

    deadline = time.monotonic() + 30.0
    while True:  # the reset answers before the first frame from the new camera pose is published
        new_pose, new_stamp, new_tree = late_joiner(graph_domain)
        optical = new_tree.lookup("base", "camera_color_optical_frame").matrix
        if not (np.allclose(new_pose, pose, atol=1e-6) or np.allclose(optical, pose, atol=1e-6)):
            break
        assert time.monotonic() < deadline, "the camera did not move with the reset (randomize_camera is on)"
        time.sleep(0.5)
    assert new_stamp > stamp
    assert np.allclose(camera_in_base(new_tree, new_stamp), new_pose, atol=1e-6)
