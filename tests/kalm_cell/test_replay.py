"""`kalm replay`: a bag recorded here is published with its timing and decodes; damaged bags are clear errors."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image, JointState

from kalm_cell.cli import main
from kalm_cell.errors import CliError
from kalm_cell.replay import BagMessage, Player, bag_messages, bag_paths, bag_topics
from kalm_msgs_py.bags import open_bag
from kalm_msgs_py.image import color_to_rgb
from kalm_msgs_py.joints import joint_state_to_data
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
    assert not infos["/camera/camera/color/image_raw"].reliable  # sensor data, as realsense2_camera offers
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
    ros.node.create_subscription(Image, "/camera/camera/color/image_raw", received["color"].append,
                                 qos_profile_sensor_data)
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
