"""rosbags typestore with kalm_msgs registered from the same .msg files the colcon build uses.

Bags with our types then read (and write) without a ROS build. Reading errors name the bag.
"""

from __future__ import annotations

import os
import re
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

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


def first_message(path: str | Path, topic: str) -> Any:
    """The first message on `topic` in a bag (deserialised, rosbags type); an error names a missing topic."""
    reader = open_bag(path)
    try:
        connections = [c for c in reader.connections if c.topic == topic]
        # rosbags reads every topic when given no connection: a missing topic must not get there
        for connection, _, data in reader.messages(connections=connections) if connections else ():
            return reader.deserialize(data, connection.msgtype)
    finally:
        reader.close()
    raise MessageFormatError(f"{path}: {topic}", "no message on this topic in the bag")


# rclpy field type -> numpy dtype of the matching rosbags array field
_NUMERIC = {"double": np.float64, "float": np.float32, "int8": np.int8, "uint8": np.uint8, "octet": np.uint8,
            "int16": np.int16, "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32, "int64": np.int64,
            "uint64": np.uint64, "boolean": np.bool_, "char": np.uint8}
_ARRAY = re.compile(r"^(?P<element>[^\[]+)\[\d*\]$")
_SEQUENCE = re.compile(r"^sequence<(?P<element>[^,>]+)(, *\d+)?>$")


def to_bag_message(msg: Any, store: Any = None) -> Any:
    """The rosbags message equal to an rclpy message, field by field (recursively)."""
    store = store or typestore()
    module, name = type(msg).__module__.split(".")[0], type(msg).__name__
    kind = "srv" if type(msg).__module__.split(".")[1] == "srv" else "msg"
    typename = f"{module}/{kind}/{name}"
    if typename not in store.types:
        raise MessageFormatError(typename, "is not a type the bag typestore knows")
    fields = {field: _to_bag_value(getattr(msg, field), kind_text, store)
              for field, kind_text in msg.get_fields_and_field_types().items()}
    return store.types[typename](**fields)


def _to_bag_value(value: Any, kind: str, store: Any) -> Any:
    match = _SEQUENCE.match(kind) or _ARRAY.match(kind)
    element = match.group("element").strip() if match else kind
    if "/" in element:  # nested message(s)
        return [to_bag_message(v, store) for v in value] if match else to_bag_message(value, store)
    if match and element in _NUMERIC:
        if isinstance(value, (bytes, bytearray, memoryview)) or getattr(value, "typecode", None) == "B":
            return np.frombuffer(memoryview(value), dtype=np.uint8).astype(_NUMERIC[element], copy=False)
        return np.asarray(value, dtype=_NUMERIC[element])
    return list(value) if match else value


def serialize_for_bag(msg: Any) -> bytes:
    """CDR bytes of an rclpy message, exactly as long as the message (see the note below).

    rclpy's serialize_message can return trailing padding (seen on JointState with empty velocity/effort), which
    rosbags and other strict readers reject as "CDR message size mismatch"; rosbags' serializer writes the exact
    size, so bags we record read everywhere.
    """
    store = typestore()
    bag_message = to_bag_message(msg, store)
    return bytes(store.serialize_cdr(bag_message, bag_message.__msgtype__))
