"""`kalm record`: one complete MCAP bag per successful demo, with every topic decodable; no half bags; an old bag
replaced (--overwrite) only by a complete new one."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from kalm_cell import record as recorder
from kalm_cell.cli import main
from kalm_cell.record import RecordSettings, record
from kalm_msgs_py.bags import open_bag
from kalm_msgs_py.camera import camera_info_to_intrinsics
from kalm_msgs_py.frames import TransformTree
from kalm_msgs_py.image import color_to_rgb, depth_to_metres
from kalm_msgs_py.joints import joint_state_to_data
from kalm_msgs_py.poses import pose_to_matrix
from kalm_msgs_py.tf import tf_message_to_transforms
from kalm_planner.description import FR3_JOINT_NAMES


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demos")
    assert main(["record", "--task", "button-top", "--demos", "1", "--out", str(out), "--rate", "2"]) == 0
    return out


def _messages(bag: Path) -> dict[str, list]:
    reader = open_bag(bag)
    found: dict[str, list] = {}
    for connection, stamp, raw in reader.messages():
        found.setdefault(connection.topic, []).append((stamp, reader.deserialize(raw, connection.msgtype)))
    reader.close()
    return found


def test_one_complete_bag_per_demo_and_no_partial_left(demos: Path) -> None:
    assert sorted(p.name for p in demos.iterdir()) == ["button-top_seed0000"]
    bag = demos / "button-top_seed0000"
    assert (bag / "metadata.yaml").is_file() and (bag / "button-top_seed0000.mcap").is_file()


def test_every_topic_decodes_with_consistent_content(demos: Path) -> None:
    messages = _messages(demos / "button-top_seed0000")
    assert set(recorder.TOPIC_TYPES) == set(messages)
    colors, depths = messages[recorder.COLOR], messages[recorder.DEPTH]
    assert len(colors) == len(depths) >= 8  # 2 Hz over a >= 4 s demo, the first frame before the arm moves
    rgb, depth = color_to_rgb(colors[0][1]), depth_to_metres(depths[0][1])
    assert rgb.shape == (480, 640, 3) and np.nanmedian(depth) > 1.0
    intrinsics = camera_info_to_intrinsics(messages[recorder.COLOR_INFO][0][1])
    assert (intrinsics.width, intrinsics.height) == (640, 480)
    joints = [joint_state_to_data(m) for _, m in messages[recorder.JOINT_STATES]]
    assert joints[0].names[:7] == FR3_JOINT_NAMES
    stamps = np.array([j.stamp for j in joints])
    assert np.all(np.diff(stamps) > 0)
    assert messages[recorder.TASK_TEXT][0][1].data == "press the button from the top"
    assert messages[recorder.TASK_STATE][-1][1].success  # the expert's demo achieved the task
    gripper = [m.data for _, m in messages[recorder.GRIPPER]]
    assert min(gripper) == 0.0  # the button is pressed with closed fingers
    camera = pose_to_matrix(messages[recorder.CAMERA_POSE][0][1].pose)
    tf = messages[recorder.TF_STATIC][0][1].transforms  # the sim bridge's tree: base -> camera_link -> ...
    assert (tf[0].header.frame_id, tf[0].child_frame_id) == ("base", "camera_link")
    optical = TransformTree(tf_message_to_transforms(messages[recorder.TF_STATIC][0][1])).lookup(
        "base", "camera_color_optical_frame")
    assert np.allclose(optical.matrix, camera, atol=1e-6)


def test_the_perception_demo_reader_reads_the_bag(demos: Path) -> None:
    from kalm_perception.demos import read_demo

    demo = read_demo(demos / "button-top_seed0000")
    assert demo.frame.rgb.shape == (480, 640, 3)


def test_an_interrupted_recording_leaves_no_bag(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = {"n": 0}
    original = recorder.DemoRecorder.__call__

    def interrupt_midway(self, cell) -> None:
        calls["n"] += 1
        if calls["n"] == 500:
            raise KeyboardInterrupt
        original(self, cell)

    monkeypatch.setattr(recorder.DemoRecorder, "__call__", interrupt_midway)
    with pytest.raises(KeyboardInterrupt):
        record(RecordSettings(task="button-top", demos=1, out=tmp_path, rate=2.0), progress=False)
    assert list(tmp_path.iterdir()) == []


def test_existing_bag_is_not_overwritten_by_default(demos: Path, capsys: pytest.CaptureFixture) -> None:
    before = os.path.getmtime(demos / "button-top_seed0000" / "metadata.yaml")
    assert main(["record", "--task", "button-top", "--demos", "1", "--out", str(demos)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert os.path.getmtime(demos / "button-top_seed0000" / "metadata.yaml") == before


def test_bad_arguments_are_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["record", "--task", "button-top", "--demos", "0", "--out", str(tmp_path)]) == 2
    assert "--demos must be > 0" in capsys.readouterr().err


def _bag_bytes(bag: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(bag.iterdir())}


def test_a_recording_that_fails_midway_leaves_the_old_demo_intact(demos: Path, tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "demos"
    shutil.copytree(demos, out)
    before = _bag_bytes(out / "button-top_seed0000")
    calls = {"n": 0}
    original = recorder.DemoRecorder.__call__

    def fail_midway(self, cell) -> None:
        calls["n"] += 1
        if calls["n"] == 500:
            raise RuntimeError("camera unplugged")
        original(self, cell)

    monkeypatch.setattr(recorder.DemoRecorder, "__call__", fail_midway)
    with pytest.raises(RuntimeError, match="camera unplugged"):
        record(RecordSettings(task="button-top", demos=1, out=out, rate=2.0, overwrite=True), progress=False)
    assert calls["n"] == 500  # the new recording had started
    assert sorted(p.name for p in out.iterdir()) == ["button-top_seed0000"]
    assert _bag_bytes(out / "button-top_seed0000") == before


def test_overwrite_replaces_a_demo_once_the_new_one_is_complete(demos: Path, tmp_path: Path) -> None:
    out = tmp_path / "demos"
    shutil.copytree(demos, out)
    before = _bag_bytes(out / "button-top_seed0000")
    [result] = record(RecordSettings(task="button-top", demos=1, out=out, rate=2.0, overwrite=True), progress=False)
    assert result.path == out / "button-top_seed0000"
    assert sorted(p.name for p in out.iterdir()) == ["button-top_seed0000"]  # no .partial, no .previous
    after = _bag_bytes(result.path)
    assert after.keys() == before.keys() and after != before  # a new bag (new time stamps), complete


def test_an_old_demo_moved_aside_is_put_back_when_its_replacement_never_arrived(tmp_path: Path) -> None:
    aside = tmp_path / recorder.PREVIOUS / "button-top_seed0003"
    aside.mkdir(parents=True)
    (aside / "metadata.yaml").write_text("old")
    replaced = tmp_path / recorder.PREVIOUS / "button-top_seed0004"  # its new bag did arrive
    replaced.mkdir()
    (tmp_path / "button-top_seed0004").mkdir()
    recorder.restore_replaced(tmp_path)
    assert (tmp_path / "button-top_seed0003" / "metadata.yaml").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["button-top_seed0003", "button-top_seed0004"]
