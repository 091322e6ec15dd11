"""Demo input from rosbag2 (MCAP and sqlite3) written here with rosbags; bad input is a named error."""

import hashlib

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from kalm_msgs_py.bags import typestore
from kalm_perception.demos import DemoError, DemoTopics, bag_paths, read_demo, read_demos
from tests.kalm_perception.perception_scenes import K, object_pose, orbit, render

TOPICS = DemoTopics(ee_pose="/ee_pose")
CAMERA = orbit(-60, 45)


def _header(store, stamp_ns, frame_id):
    Time = store.types["builtin_interfaces/msg/Time"]
    return store.types["std_msgs/msg/Header"](stamp=Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9),
                                              frame_id=frame_id)


def write_bag(path, storage=StoragePlugin.MCAP, camera_info=True, depth_scale=1.0, depth_size=None,
              tf_static=False, frame=None, ee_path=None, gripper=None, last_frame=None):
    """A demo bag: colour, aligned depth (16UC1), camera_info, an end-effector pose topic, joint states; with
    `last_frame` a second colour and depth pair 2 s later (the video's end)."""
    store = typestore()
    frame = frame if frame is not None else render(CAMERA, object_pose())[0]
    ee_path = ee_path if ee_path is not None else np.c_[np.zeros(5), np.full(5, -0.07), np.linspace(0.4, 0.06, 5)]
    depth = np.nan_to_num(frame.depth * depth_scale)
    if depth_size is not None:
        depth = depth[: depth_size[0], : depth_size[1]]
    mm = np.round(depth * 1000).astype(np.uint16)
    Image = store.types["sensor_msgs/msg/Image"]
    with Writer(path, version=9, storage_plugin=storage) as writer:
        def add(topic, msgtype, msg, stamp):
            connection = connections.get(topic) or writer.add_connection(topic, msgtype, typestore=store)
            connections[topic] = connection
            writer.write(connection, stamp, store.serialize_cdr(msg, msgtype))

        connections = {}
        stamp = 10**9
        optical = "camera_color_optical_frame"
        if camera_info:
            info = store.types["sensor_msgs/msg/CameraInfo"](
                header=_header(store, stamp, optical), height=120, width=160, distortion_model="plumb_bob",
                d=np.zeros(5), k=K.ravel(), r=np.eye(3).ravel(), p=np.c_[K, np.zeros(3)].ravel(), binning_x=0,
                binning_y=0, roi=store.types["sensor_msgs/msg/RegionOfInterest"](
                    x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
            add(TOPICS.camera_info, "sensor_msgs/msg/CameraInfo", info, stamp)
        for at, shown, millimetres in [(stamp, frame, mm)] + ([] if last_frame is None else [
                (stamp + 2 * 10**9, last_frame, np.round(np.nan_to_num(last_frame.depth) * 1000).astype(np.uint16))]):
            add(TOPICS.color, "sensor_msgs/msg/Image", Image(
                header=_header(store, at, optical), height=120, width=160, encoding="rgb8", is_bigendian=0,
                step=160 * 3, data=shown.rgb.ravel()), at)
            add(TOPICS.depth, "sensor_msgs/msg/Image", Image(
                header=_header(store, at + 10**7, optical), height=millimetres.shape[0], width=millimetres.shape[1],
                encoding="16UC1", is_bigendian=0, step=millimetres.shape[1] * 2,
                data=millimetres.view(np.uint8).ravel()), at + 10**7)
        Point, Quaternion = store.types["geometry_msgs/msg/Point"], store.types["geometry_msgs/msg/Quaternion"]
        for k, (x, y, z) in enumerate(ee_path):
            pose = store.types["geometry_msgs/msg/Pose"](position=Point(x=x, y=y, z=z),
                                                         orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
            add("/ee_pose", "geometry_msgs/msg/PoseStamped",
                store.types["geometry_msgs/msg/PoseStamped"](header=_header(store, stamp + k, "base"), pose=pose),
                stamp + k)
            if gripper is not None:  # finger joints: width 0.08 open, 0 closed
                width = 0.04 * (1.0 - gripper[k])
                state = store.types["sensor_msgs/msg/JointState"](
                    header=_header(store, stamp + k, ""), name=["fr3_finger_joint1", "fr3_finger_joint2"],
                    position=np.array([width, width]), velocity=np.zeros(0), effort=np.zeros(0))
                add("/joint_states", "sensor_msgs/msg/JointState", state, stamp + k)
        if tf_static:
            from scipy.spatial.transform import Rotation

            pose = frame.T_world_cam
            x, y, z, w = Rotation.from_matrix(pose[:3, :3]).as_quat()
            Vector3 = store.types["geometry_msgs/msg/Vector3"]
            transform = store.types["geometry_msgs/msg/Transform"](
                translation=Vector3(x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]),
                rotation=Quaternion(x=x, y=y, z=z, w=w))
            stamped = store.types["geometry_msgs/msg/TransformStamped"](
                header=_header(store, stamp, "base"), child_frame_id=optical, transform=transform)
            add("/tf_static", "tf2_msgs/msg/TFMessage", store.types["tf2_msgs/msg/TFMessage"](transforms=[stamped]),
                stamp)
    return path


def digest(path):
    h = hashlib.sha256()
    for file in sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(file.read_bytes())
    return h.hexdigest()


@pytest.mark.parametrize("storage", [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
def test_reads_a_demo_and_leaves_the_bag_untouched(tmp_path, storage):
    bag = write_bag(tmp_path / "demo", storage)
    before = digest(bag)
    demo = read_demo(bag, TOPICS, camera_pose=CAMERA)
    assert digest(bag) == before
    expected, _ = render(CAMERA, object_pose())
    assert np.array_equal(demo.frame.rgb, expected.rgb)
    assert np.nanmax(np.abs(demo.frame.depth - expected.depth)) < 6e-4  # millimetre rounding
    assert demo.ee_positions.shape == (5, 3) and np.isclose(demo.ee_positions[-1, 2], 0.06)
    assert demo.final_frame is None  # one frame: nothing to tell what moved


def test_the_videos_last_frame_comes_with_the_demo(tmp_path):
    turned, _ = render(CAMERA, object_pose(30))
    bag = write_bag(tmp_path / "demo", last_frame=turned)
    demo = read_demo(bag, TOPICS, camera_pose=CAMERA)
    assert np.array_equal(demo.final_frame.rgb, turned.rgb) and not np.array_equal(demo.frame.rgb, turned.rgb)
    assert np.nanmax(np.abs(demo.final_frame.depth - turned.depth)) < 6e-4
    assert np.array_equal(demo.final_frame.T_world_cam, demo.frame.T_world_cam)


def test_extrinsics_from_tf_static(tmp_path):
    bag = write_bag(tmp_path / "demo", tf_static=True)
    demo = read_demo(bag, TOPICS)
    assert np.allclose(demo.frame.T_world_cam, CAMERA, atol=1e-6)


def test_folder_of_bags(tmp_path):
    for name in ("b", "a"):
        write_bag(tmp_path / "demos" / name)
    assert [p.name for p in bag_paths(tmp_path / "demos")] == ["a", "b"]
    assert len(read_demos([tmp_path / "demos"], TOPICS, camera_pose=CAMERA)) == 2


@pytest.mark.parametrize("kwargs, topics, message", [
    ({"camera_info": False}, TOPICS, "topic '/camera/camera/color/camera_info' is not in the bag"),
    ({"depth_scale": 0.0}, TOPICS, "depth has no valid pixel"),
    ({"depth_size": (100, 160)}, TOPICS, "differ in size"),
    ({}, DemoTopics(ee_pose="/ee_pose", color="/camera/rgb"), "topic '/camera/rgb' is not in the bag"),
    ({}, DemoTopics(), "no end-effector path"),
    ({}, TOPICS, None),  # no camera pose, no /tf_static
])
def test_bad_input_is_a_named_error(tmp_path, kwargs, topics, message):
    bag = write_bag(tmp_path / "demo", **kwargs)
    pose = None if message is None else CAMERA
    with pytest.raises(DemoError, match=message or "no camera extrinsics") as error:
        read_demo(bag, topics, camera_pose=pose)
    assert str(bag) in str(error.value)


def test_missing_path_is_named(tmp_path):
    with pytest.raises(DemoError, match="no such file"):
        bag_paths(tmp_path / "nothing")
