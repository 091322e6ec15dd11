"""`kalm replay`: a bag recorded here is published with its timing and decodes; damaged bags are clear errors."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image, JointState

from kalm_cell.cli import main
from kalm_cell.replay import BagMessage, Player, bag_messages, bag_paths, bag_topics
from kalm_msgs_py.bags import open_bag
from kalm_msgs_py.image import color_to_rgb
from kalm_msgs_py.joints import joint_state_to_data
from kalm_runtime.errors import CliError
from kalm_runtime.qos import camera_qos
from tests.ros_harness import wait_for

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("replay")
    assert main(["record", "--task", "button-top", "--demos", "1", "--out", str(out), "--rate", "2",
                 "--joint-rate", "20"]) == 0
    return out / "button-top_seed0000"


def test_topics_keep_the_recorded_qos(bag: Path) -> None:
    reader = open_bag(bag)
    infos = {i.topic: i for i in bag_topics(reader, None, bag)}
    reader.close()
    assert infos["/camera/camera/color/image_raw"].reliable  # as realsense2_camera offers it
    assert not infos["/franka_robot_state_broadcaster/current_pose"].reliable  # best effort, as franka_ros2
    assert infos["/joint_states"].reliable
    assert infos["/tf_static"].transient_local


def test_messages_come_in_time_order_from_offset_zero(bag: Path) -> None:
    reader = open_bag(bag)
    messages = list(bag_messages(reader, ["/joint_states", "/camera/camera/color/image_raw"], bag))
    reader.close()
    offsets = [m.offset_ns for m in messages]
    assert offsets[0] == 0 and offsets == sorted(offsets)
    assert {m.topic for m in messages} == {"/joint_states", "/camera/camera/color/image_raw"}


def test_player_waits_the_scaled_offsets(monkeypatch: pytest.MonkeyPatch) -> None:
    import kalm_cell.replay as replay

    clock = {"now": 0.0}
    monkeypatch.setattr(replay.time, "monotonic", lambda: clock["now"])
    monkeypatch.setattr(replay.time, "sleep", lambda s: clock.__setitem__("now", clock["now"] + s))
    sent = []

    class Recorder:
        def publish(self, data):
            sent.append((clock["now"], data))

    player = Player(node=None, publish_clock=False)
    player.publishers["/a"] = Recorder()
    messages = [BagMessage("/a", offset, b"x") for offset in (0, 1_000_000_000, 3_000_000_000)]
    assert player.play(iter(messages), rate=2.0, bag_start_ns=0) == 3
    assert [t for t, _ in sent] == pytest.approx([0.0, 0.5, 1.5])


def test_replay_publishes_decodable_messages(ros, bag: Path) -> None:
    received: dict[str, list] = {"joints": [], "color": []}
    ros.node.create_subscription(JointState, "/joint_states", received["joints"].append, 100)
    ros.node.create_subscription(Image, "/camera/camera/color/image_raw", received["color"].append, camera_qos())
    process = subprocess.Popen([sys.executable, "-m", "kalm_cell.cli", "replay", str(bag), "--rate", "4",
                                "--wait", "30", "--topics", "/joint_states", "/camera/camera/color/image_raw"],
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        output, _ = process.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate()
    assert process.returncode == 0, output
    assert wait_for(lambda: len(received["joints"]) > 50 and received["color"], timeout=10), \
        f"{output} received {len(received['joints'])} joint states, {len(received['color'])} images"
    states = [joint_state_to_data(m) for m in received["joints"]]
    assert np.all(np.diff([s.stamp for s in states]) > 0)
    assert color_to_rgb(received["color"][0]).shape == (480, 640, 3)


def test_truncated_bag_is_a_clear_error(bag: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    damaged = tmp_path / "damaged"
    shutil.copytree(bag, damaged)
    mcap = next(damaged.glob("*.mcap"))
    os.truncate(mcap, mcap.stat().st_size // 2)
    assert main(["replay", str(damaged)]) == 2
    error = capsys.readouterr().err
    assert str(damaged) in error and "truncated or damaged" in error


def test_missing_bag_and_topic_are_clear_errors(bag: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["replay", str(tmp_path / "nope")]) == 2
    assert "no such bag" in capsys.readouterr().err
    assert main(["replay", str(bag), "--topics", "/not/there"]) == 2
    assert "['/not/there'] not in the bag" in capsys.readouterr().err
    with pytest.raises(CliError, match="neither a rosbag2"):
        bag_paths([tmp_path])


FRANKA_STATE = "franka_msgs/msg/FrankaRobotState"  # franka_ros2's robot state; not installed here


def _real_cell_bag(path: Path) -> np.ndarray:
    """A bag laid out as `ros2 bag record -s mcap` writes it on a real cell: realsense2_camera's reliable camera
    topics, franka_ros2's joint states and best-effort tool pose, and a franka_msgs type this machine lacks."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_types_from_msg

    from kalm_cell.record import _qos
    from kalm_msgs_py.bags import serialize_for_bag, typestore
    from kalm_msgs_py.image import array_to_image
    from kalm_msgs_py.joints import data_to_joint_state
    from kalm_msgs_py.poses import matrix_to_pose
    from kalm_msgs_py.stamps import make_header

    store = typestore()
    store.register(get_types_from_msg("float64[7] q\nuint8 robot_mode", FRANKA_STATE))
    rgb = np.random.default_rng(3).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    names = [f"fr3_joint{i}" for i in range(1, 8)] + ["fr3_finger_joint1", "fr3_finger_joint2"]
    topics = {"/camera/camera/color/image_raw": ("sensor_msgs/msg/Image", True),
              "/joint_states": ("sensor_msgs/msg/JointState", True),
              "/franka_robot_state_broadcaster/current_pose": ("geometry_msgs/msg/PoseStamped", False),
              "/franka_robot_state_broadcaster/robot_state": (FRANKA_STATE, True)}
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {topic: writer.add_connection(topic, msgtype, typestore=store,
                                                    offered_qos_profiles=[_qos(reliable, 5)])
                       for topic, (msgtype, reliable) in topics.items()}
        for i in range(20):  # 1 s at 20 Hz
            stamp = 1_700_000_000 + i * 0.05
            ns = int(stamp * 1e9)
            writer.write(connections["/joint_states"], ns, serialize_for_bag(
                data_to_joint_state(names, np.full(9, 0.01 * i), stamp=stamp)))
            writer.write(connections["/franka_robot_state_broadcaster/current_pose"], ns, serialize_for_bag(
                PoseStamped(header=make_header("fr3_link0", stamp), pose=matrix_to_pose(np.eye(4)))))
            state = store.types[FRANKA_STATE](q=np.zeros(7), robot_mode=2)
            writer.write(connections["/franka_robot_state_broadcaster/robot_state"], ns,
                         bytes(store.serialize_cdr(state, FRANKA_STATE)))
            if i % 4 == 0:
                writer.write(connections["/camera/camera/color/image_raw"], ns, serialize_for_bag(
                    array_to_image(rgb, "rgb8", "camera_color_optical_frame", stamp)))
    return rgb


def test_a_real_cell_bag_replays_and_unknown_types_are_skipped_by_name(ros, tmp_path: Path) -> None:
    bag = tmp_path / "rosbag2_real_cell"
    rgb = _real_cell_bag(bag)
    received: dict[str, list] = {"joints": [], "color": [], "pose": []}
    ros.node.create_subscription(JointState, "/joint_states", received["joints"].append, 100)
    ros.node.create_subscription(Image, "/camera/camera/color/image_raw", received["color"].append, camera_qos())
    ros.node.create_subscription(PoseStamped, "/franka_robot_state_broadcaster/current_pose",
                                 received["pose"].append, qos_profile_sensor_data)
    process = subprocess.run([sys.executable, "-m", "kalm_cell.cli", "replay", str(bag), "--rate", "2",
                              "--wait", "30"], cwd=ROOT, capture_output=True, text=True, timeout=90,
                             env=dict(os.environ, PYTHONUNBUFFERED="1"))
    output = process.stdout + process.stderr
    assert process.returncode == 0, output
    assert f"skipping /franka_robot_state_broadcaster/robot_state: message type {FRANKA_STATE}" in output
    assert "published 45 message(s)" in output  # 20 joint states + 20 poses + 5 images; the franka state skipped
    # The writers are keep-last as recorded (joint states 5 deep) and the camera reader keep-last 2: a reader
    # slower than the 2x replay may miss older samples, but what arrives is the bag's, in order, up to the last.
    last_joint = lambda: joint_state_to_data(received["joints"][-1]).position[0]  # noqa: E731
    last_image = lambda: received["color"][-1].header.stamp  # noqa: E731  (the bag's last, i = 16: t0 + 0.8 s)
    assert wait_for(lambda: received["joints"] and np.isclose(last_joint(), 0.19) and received["color"]
                    and abs(last_image().sec + 1e-9 * last_image().nanosec - 1_700_000_000.8) < 1e-3,
                    timeout=10), f"{output} received {len(received['joints'])} joint states, " \
                                 f"{len(received['color'])} images"
    values = [joint_state_to_data(m).position[0] for m in received["joints"]]
    assert values == sorted(values) and len(received["joints"]) >= 5
    assert all(np.isclose(v * 100, round(v * 100)) for v in values)  # each one a recorded sample (0.01 * i)
    np.testing.assert_array_equal(color_to_rgb(received["color"][-1]), rgb)
    assert joint_state_to_data(received["joints"][-1]).names[0] == "fr3_joint1"
    assert received["pose"], "best-effort tool pose not received"


def test_duration_plays_only_the_first_seconds_of_the_bag(bag: Path) -> None:
    reader = open_bag(bag)
    offsets = [m.offset_ns for m in bag_messages(reader, ["/joint_states"], bag)]
    reader.close()
    expected = sum(offset <= 500_000_000 for offset in offsets)
    assert 0 < expected < len(offsets)
    process = subprocess.run([sys.executable, "-m", "kalm_cell.cli", "replay", str(bag), "--duration", "0.5",
                              "--rate", "4", "--wait", "0", "--topics", "/joint_states"], cwd=ROOT,
                             capture_output=True, text=True, timeout=60)
    assert process.returncode == 0, process.stdout + process.stderr
    assert f"published {expected} message(s)" in process.stdout
    assert main(["replay", str(bag), "--duration", "0"]) == 2


def _replay(*args: str, timeout: float = 90) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "kalm_cell.cli", "replay", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout, env=dict(os.environ, PYTHONUNBUFFERED="1"))


def test_tf_static_plays_latched_with_the_recorded_camera_tree(ros, bag: Path) -> None:
    """Issue 30: every replay warned "skipping /tf_static: message type tf2_msgs/msg/TFMessage is not installed"."""
    from tf2_msgs.msg import TFMessage

    from kalm_msgs_py.tf import tf_message_to_transforms
    from kalm_runtime.qos import STATIC_TF_LISTENER

    received: list = []
    ros.node.create_subscription(TFMessage, "/tf_static", received.append, STATIC_TF_LISTENER)
    result = _replay(str(bag), "--topics", "/tf_static", "--wait", "30")
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert "skipping" not in output and "published 1 message(s)" in output
    assert wait_for(lambda: received, timeout=10), output
    links = {(t.parent, t.child) for t in tf_message_to_transforms(received[0])}
    assert ("base", "camera_link") in links and ("camera_link", "camera_color_frame") in links


def test_a_missing_workspace_type_names_the_fix(monkeypatch: pytest.MonkeyPatch) -> None:
    import kalm_cell.replay as replay
    from kalm_cell.replay import TopicInfo

    warnings: list[str] = []

    class Node:
        def get_logger(self):
            return type("Logger", (), {"warning": staticmethod(warnings.append)})()

    monkeypatch.setattr(replay, "message_class", lambda _msgtype: None)
    player = Player(Node(), publish_clock=False)
    player.add(TopicInfo("/tf_static", "tf2_msgs/msg/TFMessage", True, True, 1))
    player.add(TopicInfo("/franka/state", "franka_msgs/msg/FrankaRobotState", True, False, 1))
    assert player.skipped == {"/tf_static": "tf2_msgs/msg/TFMessage",
                              "/franka/state": "franka_msgs/msg/FrankaRobotState"}
    assert "run `make setup` (builds ros2_ws)" in warnings[0]
    assert warnings[1].endswith("(install its interface package)")


def test_replay_refuses_topics_a_live_publisher_serves_and_publishes_nothing(ros, bag: Path) -> None:
    """Issue 30: `kalm replay --loop` into the running sim cell made its trials fail, and nothing warned."""
    received: list = []
    ros.node.create_subscription(Image, "/camera/camera/color/image_raw", received.append, camera_qos())
    live = ros.node.create_publisher(JointState, "/joint_states", 10)  # as a running cell's bridge
    result = _replay(str(bag), "--topics", "/joint_states", "/camera/camera/color/image_raw", "--wait", "5")
    assert result.returncode == 2, result.stdout + result.stderr
    error = result.stderr
    assert "live publishers already serve /joint_states (by /kalm_test_client)" in error
    assert "replay only the others (--topics /camera/camera/color/image_raw)" in error
    assert "--allow-live-topics" in error and "/camera/camera/color/image_raw (by" not in error
    time.sleep(1.0)
    assert not received, "the refused replay published"
    ros.node.destroy_publisher(live)


def test_allow_live_topics_publishes_with_a_warning_and_progress_shows(ros, bag: Path) -> None:
    received: list = []
    ros.node.create_subscription(JointState, "/joint_states", received.append, 100)
    live = ros.node.create_publisher(JointState, "/joint_states", 10)
    try:
        result = _replay(str(bag), "--topics", "/joint_states", "--duration", "2.5", "--wait", "5",
                         "--allow-live-topics")
    finally:
        ros.node.destroy_publisher(live)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "/joint_states: publishing alongside live publisher(s) /kalm_test_client" in result.stderr
    assert wait_for(lambda: len(received) > 20, timeout=10), f"{len(received)} joint states"
    # stderr is no terminal here: a progress line every PROGRESS_PERIOD (1 s) of the 2.5 s pass
    lines = [line for line in result.stderr.splitlines() if line.startswith(f"{bag.name}: ") and "/2.5 s, " in line]
    assert len(lines) >= 2, result.stderr
    seconds = [float(line.split(": ")[1].split("/")[0]) for line in lines]
    assert seconds == sorted(seconds) and 0 < seconds[0] < 2.5


def test_a_live_publisher_that_appears_mid_play_stops_the_replay(ros, bag: Path) -> None:
    received: list = []
    ros.node.create_subscription(JointState, "/joint_states", received.append, 100)
    process = subprocess.Popen([sys.executable, "-m", "kalm_cell.cli", "replay", str(bag), "--loop", "--topics",
                                "/joint_states", "--wait", "5"], cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        assert wait_for(lambda: len(received) > 5 or process.poll() is not None, timeout=60)
        assert process.poll() is None, process.communicate()
        live = ros.node.create_publisher(JointState, "/joint_states", 10)
        started = time.monotonic()
        _, error = process.communicate(timeout=30)
        stopped_after = time.monotonic() - started
        ros.node.destroy_publisher(live)
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
            process.communicate()
    assert process.returncode == 2, error
    assert "live publishers already serve /joint_states (by /kalm_test_client)" in error
    assert stopped_after < 15, f"stopped {stopped_after:.1f} s after the publisher appeared"


def test_progress_bar_on_a_terminal(capsys: pytest.CaptureFixture) -> None:
    from kalm_cell.replay import PlayProgress

    progress = PlayProgress(loop=False, tty=True)
    progress.start("demo_00", 2.0)
    progress.update(1.0, 5)
    progress.finish(Path("demos/demo_00"), 7)
    captured = capsys.readouterr()
    assert "demo_00: 2.0/2.0 s" in captured.err and "7 msgs" in captured.err
    assert captured.out == "demos/demo_00: published 7 message(s)\n"
    looping = PlayProgress(loop=True, tty=False)
    looping.start("demo_00", 0.05)
    looping.finish(Path("demos/demo_00"), 3)
    assert capsys.readouterr().out == "", "a --loop pass prints no line of its own"
