"""rosbags typestore with kalm_msgs registered from the same .msg files the colcon build uses.

Bags with our types then read (and write) without a ROS build. Reading errors name the bag.
"""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Any

from kalm_msgs_py.errors import MessageFormatError

_SOURCE_MSG_DIR = Path(__file__).resolve().parent.parent / "ros2_ws" / "src" / "kalm_msgs" / "msg"


def kalm_msg_dir() -> Path:
    """The kalm_msgs .msg folder: the source tree, else an installed share/kalm_msgs/msg on AMENT_PREFIX_PATH."""
    if _SOURCE_MSG_DIR.is_dir():
        return _SOURCE_MSG_DIR
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        candidate = Path(prefix) / "share" / "kalm_msgs" / "msg"
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError("kalm_msgs .msg files not found in the source tree or on AMENT_PREFIX_PATH")


@lru_cache(maxsize=1)
def typestore() -> Any:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict[str, Any] = {}
    for msg_file in sorted(kalm_msg_dir().glob("*.msg")):
        types.update(get_types_from_msg(msg_file.read_text(), f"kalm_msgs/msg/{msg_file.stem}"))
    store.register(types)
    return store


def open_bag(path: str | Path) -> Any:
    """An opened rosbags AnyReader over one rosbag2 (MCAP or sqlite3) directory or file, with a clear error."""
    from rosbags.highlevel import AnyReader

    path = Path(path)
    if not path.exists():
        raise MessageFormatError(str(path), "bag not found")
    try:
        reader = AnyReader([path], default_typestore=typestore())
        reader.open()
    except Exception as exc:  # rosbags raises several unrelated types for damaged bags
        raise MessageFormatError(str(path), f"cannot be read as a rosbag2 ({type(exc).__name__}: {exc})") from None
    return reader
