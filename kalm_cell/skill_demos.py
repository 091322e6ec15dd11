"""Turn recorded demo bags into the policy's training demos (SKILL_DIR/demos/*.npz, see kalm_policy/skill.py).

Per bag: the tool pose over time (from the franka_ros2 `current_pose` topic when recorded, else forward kinematics
of `/joint_states` with the planner's Franka model), the gripper opening (`/kalm/demo/gripper` when recorded, else
the finger joints), and `demo_index`, the bag's row in the distilled matches (skill.json's `demo_names`: the seed
demo first). The bags are only read.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kalm_msgs_py.bags import open_bag
from kalm_msgs_py.errors import MessageFormatError

FINGER_OPEN_WIDTH = 0.08  # m between the Franka hand's fingers when fully open


@dataclass(frozen=True)
class DemoTopicNames:
    tool_pose: str = "/franka_robot_state_broadcaster/current_pose"
    joint_states: str = "/joint_states"
    gripper: str = "/kalm/demo/gripper"


class DemoExportError(ValueError):
    """A bag that cannot become a training demo; the message names the bag and the topic."""


def demo_bags(demos: Path | list[Path]) -> list[Path]:
    """Bag directories (or .mcap/.db3 files) in a folder, or the given list, in sorted name order."""
    if isinstance(demos, Path):
        if not demos.is_dir():
            raise DemoExportError(f"{demos}: demo folder not found")
        found = sorted(p for p in demos.iterdir() if (p / "metadata.yaml").exists() or p.suffix in (".mcap", ".db3"))
        if not found:
            raise DemoExportError(f"{demos}: no rosbag2 demos inside (expected folders with metadata.yaml)")
        return found
    return sorted(Path(p) for p in demos)


def read_tool_path(bag: Path, topics: DemoTopicNames = DemoTopicNames()) -> tuple[np.ndarray, np.ndarray]:
    """(T, 4, 4) tool poses in the robot base frame and (T,) gripper openings in [0 closed, 1 open]."""
    from kalm_msgs_py.joints import joint_state_to_data
    from kalm_msgs_py.poses import pose_to_matrix

    reader = open_bag(bag)
    try:
        present = {c.topic for c in reader.connections}
        stream: dict[str, list[tuple[int, object]]] = {t: [] for t in (topics.tool_pose, topics.joint_states,
                                                                         topics.gripper) if t in present}
        connections = [c for c in reader.connections if c.topic in stream]
        for connection, stamp, raw in reader.messages(connections=connections) if connections else ():  # none: all
            stream[connection.topic].append((stamp, reader.deserialize(raw, connection.msgtype)))
    except MessageFormatError as exc:
        raise DemoExportError(str(exc)) from None
    finally:
        reader.close()
    try:
        if stream.get(topics.tool_pose):
            stamps = np.array([s for s, _ in stream[topics.tool_pose]])
            poses = np.stack([pose_to_matrix(m.pose, topics.tool_pose) for _, m in stream[topics.tool_pose]])
        elif stream.get(topics.joint_states):
            stamps, poses = _forward_kinematics([(s, joint_state_to_data(m, topics.joint_states))
                                                 for s, m in stream[topics.joint_states]])
        else:
            raise DemoExportError(f"{bag}: neither '{topics.tool_pose}' nor '{topics.joint_states}' was recorded")
        gripper = _gripper(bag, stream, topics, stamps)
    except MessageFormatError as exc:
        raise DemoExportError(f"{bag}: {exc}") from None
    if len(poses) < 2:
        raise DemoExportError(f"{bag}: only {len(poses)} tool pose(s): not a demonstration")
    return poses, gripper


def _forward_kinematics(states: list) -> tuple[np.ndarray, np.ndarray]:
    from kalm_planner.description import load_franka

    franka = load_franka()
    data = franka.model.createData()
    stamps = np.array([s for s, _ in states])
    poses = np.stack([franka.tool_pose(franka.description.arm_positions(d.names, d.position), data)
                      for _, d in states])
    return stamps, poses


def _gripper(bag: Path, stream: dict, topics: DemoTopicNames, stamps: np.ndarray) -> np.ndarray:
    if stream.get(topics.gripper):
        times = np.array([s for s, _ in stream[topics.gripper]])
        values = np.array([float(m.data) for _, m in stream[topics.gripper]])
    elif stream.get(topics.joint_states):
        from kalm_msgs_py.joints import joint_state_to_data

        times, widths = [], []
        for stamp, message in stream[topics.joint_states]:
            data = joint_state_to_data(message, topics.joint_states)
            fingers = [p for n, p in zip(data.names, data.position, strict=True) if "finger" in n]
            if fingers:
                times.append(stamp)
                widths.append(sum(fingers))
        if not widths:
            raise DemoExportError(f"{bag}: no gripper state ('{topics.gripper}' missing, no finger joints on "
                                  f"'{topics.joint_states}')")
        times, values = np.array(times), np.array(widths) / FINGER_OPEN_WIDTH
    else:
        raise DemoExportError(f"{bag}: no gripper state: '{topics.gripper}' and '{topics.joint_states}' missing")
    # the command in force at each pose stamp (last value at or before it)
    index = np.clip(np.searchsorted(times, stamps, side="right") - 1, 0, len(values) - 1)
    return np.clip(values[index], 0.0, 1.0)


def export_policy_demos(demos: Path | list[Path], skill_dir: Path,
                        topics: DemoTopicNames = DemoTopicNames()) -> list[Path]:
    """Write SKILL_DIR/demos/demo_XX.npz for every bag; returns the written files."""
    out = Path(skill_dir) / "demos"
    bags = demo_bags(demos)
    rows = distilled_rows(Path(skill_dir), bags)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for index, bag in enumerate(bags):
        poses, gripper = read_tool_path(bag, topics)
        path = out / f"demo_{index:02d}.npz"
        np.savez(path, ee_poses=poses, gripper=gripper, demo_index=np.array(rows[index]), source=np.array(str(bag)))
        written.append(path)
    return written


def distilled_rows(skill_dir: Path, bags: list[Path]) -> list[int]:
    """Each bag's row in the skill's distilled matches: distillation puts its seed demo first and records the
    order in skill.json (`demo_names`); a skill without it saw the bags in sorted name order."""
    import json

    metadata_file = skill_dir / "skill.json"
    names = json.loads(metadata_file.read_text()).get("demo_names") if metadata_file.is_file() else None
    if names is None:
        return list(range(len(bags)))
    missing = [bag.name for bag in bags if bag.name not in names]
    if missing:
        raise DemoExportError(f"{metadata_file}: bag(s) {missing} were not among the distilled demos {names}")
    return [names.index(bag.name) for bag in bags]
