import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from std_msgs.msg import Float32

from kalm_cell.record import GRIPPER, JOINT_STATES, TOOL_POSE, DemoBagWriter
from kalm_cell.skill_demos import DemoExportError, export_policy_demos, read_tool_path
from kalm_msgs_py.joints import data_to_joint_state
from kalm_msgs_py.poses import matrix_to_pose
from kalm_planner.description import FR3_JOINT_NAMES, READY_POSE, load_franka


def _write_demo(path, with_tool_pose: bool, steps: int = 20):
    franka = load_franka()
    writer = DemoBagWriter(path)
    q_path = np.linspace(READY_POSE, READY_POSE + 0.2, steps)
    for i, q in enumerate(q_path):
        stamp = 1_000_000_000 + i * 20_000_000
        state = data_to_joint_state(list(FR3_JOINT_NAMES) + ["fr3_finger_joint1", "fr3_finger_joint2"],
                                    np.concatenate([q, [0.04, 0.04] if i < steps // 2 else [0.01, 0.01]]))
        writer.write(JOINT_STATES, state, stamp)
        if with_tool_pose:
            writer.write(TOOL_POSE, PoseStamped(pose=matrix_to_pose(franka.tool_pose(q))), stamp)
            writer.write(GRIPPER, Float32(data=1.0 if i < steps // 2 else 0.0), stamp)
    writer.close()
    return franka, q_path


@pytest.mark.parametrize("with_tool_pose", [True, False])
def test_tool_path_and_gripper_from_either_source(tmp_path, with_tool_pose):
    franka, q_path = _write_demo(tmp_path / "demo", with_tool_pose)
    poses, gripper = read_tool_path(tmp_path / "demo")
    expected = np.stack([franka.tool_pose(q) for q in q_path])
    np.testing.assert_allclose(poses, expected, atol=1e-9)
    if with_tool_pose:
        np.testing.assert_array_equal(gripper, [1.0] * 10 + [0.0] * 10)
    else:  # finger widths: 0.08 m open, 0.02 m on the object
        np.testing.assert_allclose(gripper, [1.0] * 10 + [0.25] * 10)


def test_export_writes_one_npz_per_bag_in_name_order(tmp_path):
    demos = tmp_path / "demos"
    demos.mkdir()
    for name in ("b_second", "a_first"):
        _write_demo(demos / name, with_tool_pose=True, steps=6 if name == "a_first" else 8)
    before = sorted(p.name for p in (demos / "a_first").iterdir())
    written = export_policy_demos(demos, tmp_path / "skill")
    assert [p.name for p in written] == ["demo_00.npz", "demo_01.npz"]
    first = np.load(written[0])
    assert first["ee_poses"].shape == (6, 4, 4) and int(first["demo_index"]) == 0
    assert str(first["source"]).endswith("a_first")
    assert sorted(p.name for p in (demos / "a_first").iterdir()) == before  # bags untouched


def test_bag_without_poses_or_joints_is_named(tmp_path):
    writer = DemoBagWriter(tmp_path / "empty")
    writer.write(GRIPPER, Float32(data=1.0), 1)
    writer.close()
    with pytest.raises(DemoExportError, match="empty: neither '/franka_robot_state_broadcaster/current_pose'"):
        read_tool_path(tmp_path / "empty")
    (tmp_path / "no_bags").mkdir()
    with pytest.raises(DemoExportError, match="no rosbag2 demos inside"):
        export_policy_demos(tmp_path / "no_bags", tmp_path / "skill")


def test_demo_index_follows_the_distilled_order_seed_first(tmp_path):
    import json

    demos = tmp_path / "demos"
    demos.mkdir()
    for name in ("a_first", "b_second", "c_third"):
        _write_demo(demos / name, with_tool_pose=True, steps=6)
    skill = tmp_path / "skill"
    skill.mkdir()
    (skill / "skill.json").write_text(json.dumps({"demo_names": ["b_second", "a_first", "c_third"]}))
    written = export_policy_demos(demos, skill)
    assert [int(np.load(p)["demo_index"]) for p in written] == [1, 0, 2]  # a, b, c in name order
    (skill / "skill.json").write_text(json.dumps({"demo_names": ["b_second", "a_first"]}))
    with pytest.raises(DemoExportError, match=r"\['c_third'\] were not among the distilled demos"):
        export_policy_demos(demos, skill)



def test_bag_with_none_of_the_demo_topics_is_named(tmp_path):
    """A foreign bag (no tool pose, joint state or gripper connection at all) is named, not read whole."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from std_msgs.msg import String

    from kalm_msgs_py.bags import serialize_for_bag, typestore

    with Writer(tmp_path / "text_only", version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection("/task", "std_msgs/msg/String", typestore=typestore())
        writer.write(connection, 1, serialize_for_bag(String(data="open the drawer")))
    with pytest.raises(DemoExportError, match="text_only: neither"):
        read_tool_path(tmp_path / "text_only")
