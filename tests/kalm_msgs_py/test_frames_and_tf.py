"""Camera frames (REP 103 optical axes, realsense2_camera's names), static transform trees and the tf2_msgs codec."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kalm_msgs_py import MessageFormatError
from kalm_msgs_py.frames import (
    OPTICAL_IN_BODY,
    CameraFrames,
    Transform,
    TransformTree,
    camera_transforms,
    invert,
    link_in_base,
)
from kalm_msgs_py.tf import tf_message_to_transforms, transforms_to_tf_message
from kalm_runtime import graph_names

# Jazzy's type hash of tf2_msgs/msg/TFMessage, as apt Jazzy nodes announce it on /tf and /tf_static.
JAZZY_TFMESSAGE_HASH = "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"


def _pose(seed: int) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    pose[:3, 3] = np.random.default_rng(seed).uniform(-2, 2, 3)
    return pose


def test_optical_axes_follow_rep_103():
    rotation = OPTICAL_IN_BODY[:3, :3]
    assert np.allclose(rotation[:, 2], [1, 0, 0])  # optical z (forward) = body x
    assert np.allclose(rotation[:, 0], [0, -1, 0])  # optical x (right) = -body y
    assert np.allclose(rotation[:, 1], [0, 0, -1])  # optical y (down) = -body z
    quaternion = Rotation.from_matrix(rotation).as_quat()
    assert np.allclose(np.abs(quaternion), 0.5) and np.allclose(quaternion * np.sign(quaternion[3]),
                                                                [-0.5, 0.5, -0.5, 0.5])


def test_frame_names_are_realsense2_cameras_and_the_graphs():
    frames = CameraFrames()
    assert (frames.link, frames.color_optical, frames.depth_optical) == (
        graph_names.CAMERA_LINK_FRAME, graph_names.CAMERA_COLOR_OPTICAL_FRAME, graph_names.CAMERA_DEPTH_OPTICAL_FRAME)
    assert (frames.color, frames.depth) == ("camera_color_frame", "camera_depth_frame")
    assert CameraFrames.of_color_optical("wrist_color_optical_frame").link == "wrist_link"
    with pytest.raises(ValueError, match="camera_optical"):
        CameraFrames.of_color_optical("camera_optical")


@pytest.mark.parametrize("seed", range(5))
def test_the_camera_tree_gives_back_the_calibrated_pose(seed):
    pose = _pose(seed)
    tree = TransformTree(camera_transforms(pose, "base", stamp=4.5))
    color = tree.lookup("base", "camera_color_optical_frame")
    assert color.parent == "base" and color.child == "camera_color_optical_frame" and color.stamp == 4.5
    assert np.allclose(color.matrix, pose, atol=1e-12)
    assert np.allclose(tree.lookup("base", "camera_depth_optical_frame").matrix, pose, atol=1e-12)
    link = tree.lookup("base", "camera_link").matrix
    assert np.allclose(link[:3, 0], pose[:3, 2])  # the body looks along x, where the optical z looks
    assert np.allclose(link[:3, 2], -pose[:3, 1])  # body up = optical -y
    assert np.allclose(link[:3, 3], pose[:3, 3])


def test_link_in_base_undoes_a_real_cameras_extrinsics():
    """A real camera's colour optical frame sits off camera_link (realsense2_camera's factory extrinsics): the
    base -> camera_link a calibration implies, composed with the driver's tree, gives the calibration back."""
    extrinsics = np.eye(4)
    extrinsics[:3, 3] = [0.0, 0.015, 0.0]  # camera_link -> camera_color_frame, as a D435 reports it
    optical_in_link = extrinsics @ OPTICAL_IN_BODY
    calibration = _pose(5)
    tree = TransformTree([Transform("base", "camera_link", link_in_base(calibration, optical_in_link)),
                          Transform("camera_link", "camera_color_frame", extrinsics),
                          Transform("camera_color_frame", "camera_color_optical_frame", OPTICAL_IN_BODY)])
    assert np.allclose(tree.lookup("base", "camera_color_optical_frame").matrix, calibration, atol=1e-12)


def test_lookup_composes_through_a_common_root_and_says_none_when_unconnected():
    world_base, world_link = _pose(1), _pose(2)
    tree = TransformTree([Transform("world", "base", world_base, 1.0),
                          Transform("world", "camera_link", world_link, 3.0),
                          Transform("camera_link", "camera_color_optical_frame", OPTICAL_IN_BODY, 2.0)])
    found = tree.lookup("base", "camera_color_optical_frame")
    assert np.allclose(found.matrix, invert(world_base) @ world_link @ OPTICAL_IN_BODY)
    assert found.stamp == 3.0  # the newest transform on the chain
    assert tree.lookup("base", "elsewhere") is None
    tree.add([Transform("other_root", "island", np.eye(4))])
    assert tree.lookup("base", "island") is None
    assert np.allclose(tree.lookup("base", "base").matrix, np.eye(4))


def test_a_later_transform_of_a_child_replaces_the_earlier_and_a_cycle_ends():
    tree = TransformTree([Transform("base", "camera_link", _pose(1))])
    tree.add([Transform("base", "camera_link", _pose(2))])
    assert np.allclose(tree.lookup("base", "camera_link").matrix, _pose(2))
    tree.add([Transform("a", "b", np.eye(4)), Transform("b", "a", np.eye(4))])
    assert tree.lookup("base", "a") is None


def test_tf_message_round_trip_and_errors():
    from rclpy.serialization import deserialize_message, serialize_message
    from tf2_msgs.msg import TFMessage

    transforms = camera_transforms(_pose(3), "base", stamp=12.25)
    msg = deserialize_message(serialize_message(transforms_to_tf_message(transforms)), TFMessage)
    back = tf_message_to_transforms(msg)
    assert [(t.parent, t.child, t.stamp) for t in back] == [(t.parent, t.child, t.stamp) for t in transforms]
    for a, b in zip(back, transforms, strict=True):
        assert np.allclose(a.matrix, b.matrix, atol=1e-9)
    msg.transforms[0].header.frame_id = "/base"  # tf2 drops a leading slash
    assert tf_message_to_transforms(msg)[0].parent == "base"
    msg.transforms[2].transform.rotation.w = 3.0
    with pytest.raises(MessageFormatError, match=r"tf\.transforms\[2\]\.transform\.orientation"):
        tf_message_to_transforms(msg)
    with pytest.raises(MessageFormatError, match=r"tf\.transforms\[0\]"):
        transforms_to_tf_message([Transform("base", "x", np.diag([1.0, 1.0, -1.0, 1.0]))])


def test_our_tf2_msgs_is_jazzys_on_the_wire():
    """Same type hash as apt Jazzy's tf2_msgs (what discovery compares), and rosbags' upstream definition reads
    what rclpy writes."""
    from rclpy.serialization import serialize_message

    from kalm_cell.launcher.description import package_share
    from kalm_msgs_py.bags import typestore

    description = json.loads((package_share("tf2_msgs") / "msg" / "TFMessage.json").read_text())
    assert description["type_hashes"][0]["hash_string"] == JAZZY_TFMESSAGE_HASH
    raw = serialize_message(transforms_to_tf_message(camera_transforms(_pose(4), "base", stamp=1.5)))
    decoded = typestore().deserialize_cdr(raw, "tf2_msgs/msg/TFMessage")
    assert [t.child_frame_id for t in decoded.transforms][:3] == ["camera_link", "camera_color_frame",
                                                                  "camera_color_optical_frame"]
    assert np.allclose(TransformTree(tf_message_to_transforms(decoded)).lookup(
        "base", "camera_color_optical_frame").matrix, _pose(4), atol=1e-9)


def test_our_tf2_msgs_is_built_only_where_the_distribution_lacks_it():
    """ros2_ws/src/compat/tf2_msgs (for pip ROS) sits under a COLCON_IGNORE: a plain `colcon build` (the Docker
    image, a robot PC) uses apt's tf2_msgs; scripts/build_ros2_ws.sh adds our copy only where there is none."""
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    assert (root / "ros2_ws" / "src" / "compat" / "COLCON_IGNORE").is_file()
    listed = subprocess.run(["colcon", "list", "--names-only"], cwd=root / "ros2_ws", capture_output=True, text=True,
                            check=True).stdout.split()
    assert "kalm_msgs" in listed and "tf2_msgs" not in listed
    build = (root / "scripts" / "build_ros2_ws.sh").read_text()
    assert 'if [ -d "$VIRTUAL_ENV/share/tf2_msgs" ]' in build and "base_paths+=(src/compat/tf2_msgs)" in build
