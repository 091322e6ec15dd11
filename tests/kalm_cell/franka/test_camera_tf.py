"""The Franka bridge puts the hand-eye calibration on /tf_static: beside realsense2_camera's own tree only
base -> camera_link (so that base -> camera_color_optical_frame is the calibration through the driver's factory
extrinsics), or with `camera_tf:=tree` the whole tree for a driver that publishes none."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from tf2_msgs.msg import TFMessage

from kalm_msgs_py.frames import CameraFrames, Transform, TransformTree, calibration_transforms
from kalm_msgs_py.tf import tf_message_to_transforms, transforms_to_tf_message
from kalm_runtime.qos import STATIC_TF_LISTENER, STATIC_TF_PUBLISHER
from tests.processes import node_command, start_process, stop_process
from tests.ros_harness import RosHarness, wait_for

pytest.importorskip("control_msgs.action", reason="run via scripts/run_tests.sh (test-only control_msgs)")
pytestmark = pytest.mark.graph

CALIBRATION = np.array([[0.0, -0.7071068, 0.7071068, -0.35], [-1.0, 0.0, 0.0, 0.0],
                        [0.0, -0.7071068, -0.7071068, 0.9], [0.0, 0.0, 0.0, 1.0]])
FRAMES = CameraFrames()


def rotation_z(angle: float, offset: tuple[float, float, float]) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
    matrix[:3, 3] = offset
    return matrix


# realsense2_camera's part: camera_link -> colour frame (a factory offset) -> colour optical frame
DRIVER = [Transform(FRAMES.link, FRAMES.color, rotation_z(0.01, (0.0, 0.015, 0.0))),
          Transform(FRAMES.color, FRAMES.color_optical, np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0],
                                                                  [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]))]


def test_the_pure_rule_gives_only_base_to_link_beside_a_driver_and_waits_for_its_chain():
    assert calibration_transforms(CALIBRATION, "base", FRAMES, TransformTree()) is None
    (link,) = calibration_transforms(CALIBRATION, "base", FRAMES, TransformTree(DRIVER))
    tree = TransformTree([link, *DRIVER])
    assert np.allclose(tree.lookup("base", FRAMES.color_optical).matrix, CALIBRATION, atol=1e-9)
    whole = TransformTree(calibration_transforms(CALIBRATION, "base", FRAMES, None))
    assert np.allclose(whole.lookup("base", FRAMES.color_optical).matrix, CALIBRATION, atol=1e-9)


def tf_static_tree(harness: RosHarness, frames: set[str], timeout: float = 30.0) -> TransformTree:
    """The /tf_static tree a node joining now is handed (every publisher's latched message)."""
    tree = TransformTree()
    harness.node.create_subscription(TFMessage, "/tf_static",
                                     lambda m: tree.add(tf_message_to_transforms(m, "/tf_static")), STATIC_TF_LISTENER)
    assert wait_for(lambda: frames <= tree.frames, timeout), f"/tf_static has only {tree.frames}"
    return tree


@pytest.fixture
def calibration_file(tmp_path):
    path = tmp_path / "hand_eye.yaml"
    path.write_text(yaml.safe_dump({"frame_id": "base", "camera_in_base": CALIBRATION.tolist()}))
    return path


def test_beside_the_camera_driver_the_bridge_adds_base_to_camera_link(calibration_file, graph_domain):
    driver = RosHarness("fake_realsense", domain_id=graph_domain)
    publisher = driver.node.create_publisher(TFMessage, "/tf_static", STATIC_TF_PUBLISHER)
    publisher.publish(transforms_to_tf_message(DRIVER))
    bridge = start_process(node_command("kalm_franka_bridge", "-p", f"camera_calibration_file:={calibration_file}"),
                           graph_domain)
    late = RosHarness("tf_late_joiner", domain_id=graph_domain)
    try:
        tree = tf_static_tree(late, {"base", FRAMES.link, FRAMES.color_optical})
        assert np.allclose(tree.lookup("base", FRAMES.color_optical).matrix, CALIBRATION, atol=1e-6)
        assert FRAMES.depth not in tree.frames  # nothing of the driver's part is published twice
    finally:
        late.close()
        output = stop_process(bridge)
        driver.close()
    assert bridge.returncode == 0, output
    assert "camera calibration on tf_static: base -> camera_link" in output


def test_for_a_driver_without_tf_the_bridge_publishes_the_whole_tree(calibration_file, graph_domain):
    bridge = start_process(node_command("kalm_franka_bridge", "-p", f"camera_calibration_file:={calibration_file}",
                                        "-p", "camera_tf:=tree"), graph_domain)
    late = RosHarness("tf_late_joiner_tree", domain_id=graph_domain)
    try:
        tree = tf_static_tree(late, {"base", FRAMES.link, FRAMES.color_optical, FRAMES.depth_optical})
        assert np.allclose(tree.lookup("base", FRAMES.color_optical).matrix, CALIBRATION, atol=1e-6)
    finally:
        late.close()
        output = stop_process(bridge)
    assert bridge.returncode == 0, output


def test_an_unknown_camera_tf_mode_is_a_clear_start_up_error(calibration_file, graph_domain):
    bridge = start_process(node_command("kalm_franka_bridge", "-p", f"camera_calibration_file:={calibration_file}",
                                        "-p", "camera_tf:=sometimes"), graph_domain)
    try:
        output = bridge.communicate(timeout=60)[0]
    finally:
        stop_process(bridge)
    assert bridge.returncode == 2, output
    assert "parameter camera_tf: 'sometimes' is not one of ['driver', 'off', 'tree']" in output
