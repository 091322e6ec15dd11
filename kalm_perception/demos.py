"""Demonstrations from rosbag2 files (MCAP or sqlite3), read with rosbags; bags are opened read-only.

A demo is the first colour frame with its nearest aligned depth frame and the camera_info (and the last such pair
when the video has more than one frame: what the demo moved), the end-effector path
(from a pose topic, or from joint states through the Franka model's forward kinematics) and the gripper state.
Camera extrinsics come from `camera_pose` or from the bag's /tf_static chain base_frame -> camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kalm_perception.geometry import FrameError, RGBDFrame
from kalm_perception.proposal import Demo

FINGER_MAX_WIDTH = 0.08  # Franka Hand, both fingers (m)


class DemoError(ValueError):
    """A demo that cannot be used; the message names the bag, the topic and the problem."""


@dataclass(frozen=True)
class DemoTopics:
    color: str = "/camera/camera/color/image_raw"
    depth: str = "/camera/camera/aligned_depth_to_color/image_raw"
    camera_info: str = "/camera/camera/color/camera_info"
    joint_states: str = "/joint_states"
    ee_pose: str = ""             # geometry_msgs/PoseStamped in base_frame; empty = forward kinematics
    tf_static: str = "/tf_static"
    base_frame: str = "base"
    max_sync_s: float = 0.05      # colour/depth pairing tolerance


def bag_paths(spec: str | Path) -> list[Path]:
    """A bag directory / .mcap / .db3, or a folder of them (sorted by name)."""
    path = Path(spec)
    if not path.exists():
        raise DemoError(f"{path}: no such file or directory")
    if path.is_file() or (path / "metadata.yaml").is_file():
        return [path]
    found = sorted(p for p in path.iterdir() if p.suffix in (".mcap", ".db3") or (p / "metadata.yaml").is_file())
    if not found:
        raise DemoError(f"{path}: contains no rosbag2 (a folder with metadata.yaml, or .mcap / .db3 files)")
    return found


def _messages(reader: Any, topic: str, bag: Path, limit: int | None = None) -> list[tuple[int, Any]]:
    connections = [c for c in reader.connections if c.topic == topic]
    if not connections:
        available = ", ".join(sorted({c.topic for c in reader.connections}))
        raise DemoError(f"{bag}: topic '{topic}' is not in the bag (topics: {available})")
    out = []
    for connection, stamp, raw in reader.messages(connections=connections):
        out.append((stamp, reader.deserialize(raw, connection.msgtype)))
        if limit is not None and len(out) >= limit:
            break
    return out


def _header_ns(msg: Any, fallback: int) -> int:
    from kalm_msgs_py.stamps import time_to_nanoseconds

    try:
        return time_to_nanoseconds(msg.header.stamp) or fallback
    except AttributeError:
        return fallback


def read_demo(spec: str | Path, topics: DemoTopics | None = None, camera_pose: np.ndarray | None = None,
              franka=None) -> Demo:
    """One demo from one bag; every problem is a DemoError naming bag and topic."""
    from kalm_msgs_py.bags import open_bag
    from kalm_msgs_py.camera import camera_info_to_intrinsics
    from kalm_msgs_py.errors import MessageFormatError

    topics = topics or DemoTopics()
    bag = Path(spec)
    try:
        reader = open_bag(bag)
    except MessageFormatError as exc:
        raise DemoError(str(exc)) from None
    try:
        infos = _messages(reader, topics.camera_info, bag, limit=1)
        if not infos:
            raise DemoError(f"{bag}: topic '{topics.camera_info}' has no message (no camera intrinsics)")
        colors = _messages(reader, topics.color, bag, limit=1)
        depths = _messages(reader, topics.depth, bag)
        if not colors or not depths:
            empty = topics.color if not colors else topics.depth
            raise DemoError(f"{bag}: topic '{empty}' has no message")
        try:
            intrinsics = camera_info_to_intrinsics(infos[0][1], field_name=topics.camera_info)
        except MessageFormatError as exc:
            raise DemoError(f"{bag}: {exc}") from None
        camera_frame = str(infos[0][1].header.frame_id)
        if camera_pose is None:
            camera_pose = _tf_static_pose(reader, topics, camera_frame, bag)
        depth_index = _nearest_depth(colors[0], depths, topics, bag, "first")
        frame = _frame(colors[0][1], depths[depth_index][1], intrinsics, camera_pose, topics, bag, bag.name)
        last = _last_message(reader, topics.color)
        final = None
        if last[0] != colors[0][0]:  # the video's last frame: what the demo moved (`proposal.moving_pixels`)
            last_depth = _nearest_depth(last, depths, topics, bag, "last")
            final = _frame(last[1], depths[last_depth][1], intrinsics, camera_pose, topics, bag, f"{bag.name} last")
        path, gripper = _ee_path(reader, topics, bag, franka)
    finally:
        reader.close()
    return Demo(frame, path, gripper, name=bag.name, final_frame=final)


def _nearest_depth(color: tuple[int, Any], depths: list[tuple[int, Any]], topics: DemoTopics, bag: Path,
                   which: str) -> int:
    """The index of the depth frame nearest in time to a colour frame; a DemoError beyond `max_sync_s`."""
    color_ns = _header_ns(color[1], color[0])
    offsets = [abs(_header_ns(m, s) - color_ns) for s, m in depths]
    best = int(np.argmin(offsets))
    if offsets[best] > topics.max_sync_s * 1e9:
        raise DemoError(f"{bag}: no '{topics.depth}' frame within {topics.max_sync_s * 1000:.0f} ms of the {which} "
                        f"'{topics.color}' frame (nearest {offsets[best] / 1e6:.0f} ms)")
    return best


def _frame(color_msg: Any, depth_msg: Any, intrinsics: Any, camera_pose: np.ndarray, topics: DemoTopics, bag: Path,
           name: str) -> RGBDFrame:
    """One RGBD frame from a colour and a depth message; a DemoError naming the topic on bad input."""
    from kalm_msgs_py.errors import MessageFormatError
    from kalm_msgs_py.image import color_to_rgb, depth_to_metres

    try:
        rgb = color_to_rgb(color_msg, field=topics.color)
        depth = depth_to_metres(depth_msg, field=topics.depth)
    except MessageFormatError as exc:
        raise DemoError(f"{bag}: {exc}") from None
    try:
        frame = RGBDFrame(rgb, depth, intrinsics.matrix, camera_pose, name=name)
    except FrameError as exc:
        raise DemoError(f"{bag}: {exc} (topics '{topics.color}', '{topics.depth}')") from None
    if (intrinsics.height, intrinsics.width) != frame.shape:
        raise DemoError(f"{bag}: '{topics.camera_info}' says {intrinsics.width}x{intrinsics.height} but the "
                        f"images are {frame.shape[1]}x{frame.shape[0]}")
    return frame


def _last_message(reader: Any, topic: str) -> tuple[int, Any]:
    """The topic's last message, deserialized alone (a video holds thousands of frames)."""
    connections = [c for c in reader.connections if c.topic == topic]
    last = None
    for connection, stamp, raw in reader.messages(connections=connections):
        last = (connection, stamp, raw)
    connection, stamp, raw = last
    return stamp, reader.deserialize(raw, connection.msgtype)


def _ee_path(reader: Any, topics: DemoTopics, bag: Path, franka) -> tuple[np.ndarray, np.ndarray | None]:
    from kalm_msgs_py.joints import joint_state_to_data

    gripper = None
    states = []
    if topics.joint_states in {c.topic for c in reader.connections}:
        messages = _messages(reader, topics.joint_states, bag)
        states = [joint_state_to_data(m, field=topics.joint_states) for _, m in messages]
    if states:
        widths = []
        for state in states:
            fingers = [p for n, p in zip(state.names, state.position, strict=True) if "finger" in n]
            widths.append(sum(fingers) if fingers else np.nan)
        widths = np.array(widths)
        if np.isfinite(widths).all():
            gripper = np.clip(1.0 - widths / FINGER_MAX_WIDTH, 0.0, 1.0)
    if topics.ee_pose:
        from kalm_msgs_py.poses import pose_to_matrix

        poses = [pose_to_matrix(m.pose, field=topics.ee_pose) for _, m in _messages(reader, topics.ee_pose, bag)]
        if not poses:
            raise DemoError(f"{bag}: topic '{topics.ee_pose}' has no message")
        path = np.array([p[:3, 3] for p in poses])
        if gripper is not None and len(gripper) != len(path):
            gripper = np.interp(np.linspace(0, 1, len(path)), np.linspace(0, 1, len(gripper)), gripper)
        return path, gripper
    if not states:
        raise DemoError(f"{bag}: no end-effector path: topic '{topics.joint_states}' is missing or empty and no "
                        "pose topic is configured")
    if franka is None:
        from kalm_planner.description import load_franka

        franka = load_franka()
    try:
        q = np.array([franka.description.arm_positions(s.names, s.position, topics.joint_states) for s in states])
    except ValueError as exc:
        raise DemoError(f"{bag}: {exc}") from None
    return franka.tool_positions(q), gripper


def _tf_static_pose(reader: Any, topics: DemoTopics, camera_frame: str, bag: Path) -> np.ndarray:
    """base_frame -> camera_frame from the bag's static transforms (any chain through a common root)."""
    from kalm_msgs_py.errors import MessageFormatError
    from kalm_msgs_py.frames import TransformTree
    from kalm_msgs_py.tf import tf_message_to_transforms

    if topics.tf_static not in {c.topic for c in reader.connections}:
        raise DemoError(f"{bag}: no camera extrinsics: the bag has no '{topics.tf_static}' and no camera pose was "
                        f"given (pass the pose of '{camera_frame}' in '{topics.base_frame}')")
    tree = TransformTree()
    for _, msg in _messages(reader, topics.tf_static, bag):
        try:
            tree.add(tf_message_to_transforms(msg, topics.tf_static))
        except MessageFormatError as exc:
            raise DemoError(f"{bag}: {exc}") from None
    found = tree.lookup(topics.base_frame, camera_frame)
    if found is None:
        raise DemoError(f"{bag}: '{topics.tf_static}' has no chain from '{topics.base_frame}' to '{camera_frame}'")
    return found.matrix


def read_demos(specs: list[str | Path], topics: DemoTopics | None = None, camera_pose: np.ndarray | None = None,
               progress=None) -> list[Demo]:
    bags = [bag for spec in specs for bag in bag_paths(spec)]
    demos = []
    franka = None
    for k, bag in enumerate(bags):
        demos.append(read_demo(bag, topics, camera_pose, franka))
        if progress is not None:
            progress(k + 1, len(bags))
    return demos
