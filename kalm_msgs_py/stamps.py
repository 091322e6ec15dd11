"""builtin_interfaces/Time and std_msgs/Header helpers."""

from __future__ import annotations

from typing import Any


def time_to_seconds(stamp: Any) -> float:
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def time_to_nanoseconds(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def seconds_to_time(seconds: float) -> Any:
    from builtin_interfaces.msg import Time

    nanoseconds = int(round(seconds * 1e9))
    return Time(sec=nanoseconds // 1_000_000_000, nanosec=nanoseconds % 1_000_000_000)


def make_header(frame_id: str = "", stamp: float | Any = 0.0) -> Any:
    """Header from a frame id and a stamp given as seconds or as a Time message."""
    from std_msgs.msg import Header

    time = seconds_to_time(stamp) if isinstance(stamp, (int, float)) else stamp
    return Header(frame_id=frame_id, stamp=time)
