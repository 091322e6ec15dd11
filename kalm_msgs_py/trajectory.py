"""trajectory_msgs/JointTrajectory <-> arrays (positions (T, J), times (T,))."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from kalm_msgs_py.errors import MessageFormatError
from kalm_msgs_py.stamps import make_header


@dataclass(frozen=True)
class JointTrajectoryData:
    names: tuple[str, ...]
    positions: np.ndarray  # (T, J)
    times: np.ndarray  # (T,) seconds from start, strictly increasing
    velocities: np.ndarray | None = None  # (T, J) or None
    accelerations: np.ndarray | None = None  # (T, J) or None

    def __post_init__(self) -> None:
        validate_trajectory(self)


def validate_trajectory(data: JointTrajectoryData, field: str = "trajectory") -> None:
    positions, times = np.asarray(data.positions), np.asarray(data.times)
    if positions.ndim != 2 or positions.shape[1] != len(data.names):
        raise MessageFormatError(f"{field}.points", f"positions shape {positions.shape} does not fit "
                                 f"{len(data.names)} joint names")
    if times.shape != (positions.shape[0],):
        raise MessageFormatError(f"{field}.points", f"{times.size} times for {positions.shape[0]} points")
    if not (np.all(np.isfinite(positions)) and np.all(np.isfinite(times))):
        raise MessageFormatError(f"{field}.points", "contains NaN or inf")
    if times.size > 1 and np.any(np.diff(times) <= 0):
        bad = int(np.argmax(np.diff(times) <= 0)) + 1
        raise MessageFormatError(f"{field}.points[{bad}].time_from_start", "times must strictly increase")
    for label, values in (("velocities", data.velocities), ("accelerations", data.accelerations)):
        if values is not None and np.asarray(values).shape != positions.shape:
            raise MessageFormatError(f"{field}.points", f"{label} shape {np.asarray(values).shape} != "
                                     f"positions shape {positions.shape}")


def _duration_to_seconds(duration: Any) -> float:
    return float(duration.sec) + float(duration.nanosec) * 1e-9


def joint_trajectory_to_data(msg: Any, field: str = "trajectory") -> JointTrajectoryData:
    names = tuple(str(n) for n in msg.joint_names)
    points = list(msg.points)
    for i, point in enumerate(points):
        if len(point.positions) != len(names):
            raise MessageFormatError(f"{field}.points[{i}].positions", f"{len(point.positions)} values for "
                                     f"{len(names)} joint names")
    positions = np.array([list(p.positions) for p in points], dtype=float).reshape(len(points), len(names))
    times = np.array([_duration_to_seconds(p.time_from_start) for p in points], dtype=float)
    velocities = _optional_block(points, "velocities", len(names), field)
    accelerations = _optional_block(points, "accelerations", len(names), field)
    return JointTrajectoryData(names, positions, times, velocities, accelerations)


def _optional_block(points: list, attribute: str, joints: int, field: str) -> np.ndarray | None:
    lengths = {len(getattr(p, attribute)) for p in points}
    if not points or lengths == {0}:
        return None
    if lengths != {joints}:
        raise MessageFormatError(f"{field}.points[].{attribute}", f"must be empty or have {joints} values "
                                 "in every point")
    return np.array([list(getattr(p, attribute)) for p in points], dtype=float)


def data_to_joint_trajectory(data: JointTrajectoryData, frame_id: str = "", stamp: float | Any = 0.0) -> Any:
    from builtin_interfaces.msg import Duration
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    points = []
    for i, (q, t) in enumerate(zip(data.positions, data.times, strict=True)):
        nanoseconds = int(round(float(t) * 1e9))
        point = JointTrajectoryPoint(positions=[float(v) for v in q],
                                     time_from_start=Duration(sec=nanoseconds // 1_000_000_000,
                                                              nanosec=nanoseconds % 1_000_000_000))
        if data.velocities is not None:
            point.velocities = [float(v) for v in data.velocities[i]]
        if data.accelerations is not None:
            point.accelerations = [float(v) for v in data.accelerations[i]]
        points.append(point)
    return JointTrajectory(header=make_header(frame_id, stamp), joint_names=list(data.names), points=points)


def make_trajectory(names: Sequence[str], positions: np.ndarray, times: np.ndarray) -> JointTrajectoryData:
    return JointTrajectoryData(tuple(names), np.asarray(positions, dtype=float), np.asarray(times, dtype=float))
