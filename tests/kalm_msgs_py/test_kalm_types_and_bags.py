import numpy as np
import pytest

from kalm_msgs_py import MessageFormatError
from kalm_msgs_py.bags import first_message, open_bag, serialize_for_bag, typestore
from kalm_msgs_py.image import array_to_image, image_to_array
from kalm_msgs_py.kalm_types import (
    Keypoint,
    KeypointSet,
    TrajectoryCandidate,
    candidates_to_msg,
    keypoint_set_to_msg,
    msg_to_candidates,
    msg_to_keypoint_set,
)


def _keypoints() -> KeypointSet:
    rng = np.random.default_rng(3)
    return KeypointSet(skill="drawer-open", frame_id="world", camera_frame="camera_color_optical_frame",
                       stamp=4.25, keypoints=[Keypoint(i, rng.normal(size=3), rng.normal(size=6).astype(np.float32),
                                                       score=0.5, pixel=(10 + i, 20), found=i != 2)
                                              for i in range(4)])


def _candidate(seed: int) -> TrajectoryCandidate:
    poses = np.tile(np.eye(4), (48, 1, 1))
    poses[:, :3, 3] = np.random.default_rng(seed).normal(size=(48, 3))
    return TrajectoryCandidate(poses=poses, gripper=np.linspace(1, 0, 48), score=0.25 * seed, frame_id="world")


def test_keypoint_set_round_trip():
    original = _keypoints()
    back = msg_to_keypoint_set(keypoint_set_to_msg(original))
    assert (back.skill, back.frame_id, back.camera_frame, back.stamp) == ("drawer-open", "world",
                                                                        "camera_color_optical_frame", 4.25)
    np.testing.assert_array_equal(back.positions(), original.positions())
    np.testing.assert_array_equal(back.features(), original.features())
    assert [k.found for k in back.keypoints] == [True, True, False, True]
    assert back.keypoints[1].pixel == (11, 20)


def test_candidates_round_trip_and_validation():
    candidates = [_candidate(1), _candidate(2)]
    back = msg_to_candidates(candidates_to_msg(candidates))
    for a, b in zip(candidates, back, strict=True):
        np.testing.assert_allclose(b.poses, a.poses, atol=1e-12)
        np.testing.assert_allclose(b.gripper, a.gripper, atol=1e-6)
        assert b.score == a.score
    bad = _candidate(1)
    bad.gripper = bad.gripper[:-1]
    with pytest.raises(MessageFormatError, match="candidate.gripper"):
        candidates_to_msg([bad])


def test_bag_with_our_types_reads_without_the_ros_build(tmp_path):
    """Write with rosbags (CDR from rclpy), read back through the typestore built from the .msg files."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = typestore()
    keypoints = _keypoints()
    image = (np.arange(4 * 5 * 3) % 256).astype(np.uint8).reshape(4, 5, 3)
    bag = tmp_path / "demo"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        kp_conn = writer.add_connection("/kalm/keypoints", "kalm_msgs/msg/KeypointSet", typestore=store)
        image_conn = writer.add_connection("/camera/camera/color/image_raw", "sensor_msgs/msg/Image",
                                           typestore=store)
        writer.write(kp_conn, 1_000, serialize_for_bag(keypoint_set_to_msg(keypoints)))
        writer.write(image_conn, 2_000, serialize_for_bag(array_to_image(image, "rgb8")))
    reader = open_bag(bag)
    try:
        decoded = {c.topic: reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()}
    finally:
        reader.close()
    np.testing.assert_array_equal(msg_to_keypoint_set(decoded["/kalm/keypoints"]).positions(), keypoints.positions())
    np.testing.assert_array_equal(image_to_array(decoded["/camera/camera/color/image_raw"]), image)
    first = first_message(bag, "/camera/camera/color/image_raw")
    np.testing.assert_array_equal(image_to_array(first), image)
    with pytest.raises(MessageFormatError, match="/kalm/nothing: no message on this topic"):
        first_message(bag, "/kalm/nothing")


def test_unreadable_bag_names_the_path(tmp_path):
    with pytest.raises(MessageFormatError, match="bag not found"):
        open_bag(tmp_path / "missing")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "metadata.yaml").write_text("not: [a, bag")
    with pytest.raises(MessageFormatError, match=str(broken)):
        open_bag(broken)


def test_bag_bytes_have_the_exact_cdr_size():
    """rclpy's serialize_message pads some messages (JointState without velocity/effort); bags must not."""
    from rclpy.serialization import serialize_message

    from kalm_msgs_py.joints import data_to_joint_state, joint_state_to_data

    state = data_to_joint_state(["fr3_joint1", "fr3_joint2"], [0.5, -1.25])
    raw = serialize_for_bag(state)
    assert len(raw) < len(serialize_message(state))
    decoded = joint_state_to_data(typestore().deserialize_cdr(raw, "sensor_msgs/msg/JointState"))
    assert decoded.names == ("fr3_joint1", "fr3_joint2")
    np.testing.assert_array_equal(decoded.position, [0.5, -1.25])
