"""sensor_msgs/JointState <-> arrays, with lookup by joint name."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from kalm_msgs_py.errors import MessageFormatError
from kalm_msgs_py.stamps import make_header, time_to_seconds


@dataclass(frozen=True)
class JointStateData:
    names: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray  # empty when not reported
    effort: np.ndarray  # empty when not reported
    stamp: float = 0.0

    def positions_for(self, names: Sequence[str]) -> np.ndarray:
        """Positions in the order of `names`; an error names every joint that is missing."""
        index = {name: i for i, name in enumerate(self.names)}
        missing = [name for name in names if name not in index]
        if missing:
            raise MessageFormatError("joint_state.name", f"missing joint(s) {missing}; have {list(self.names)}")
        return self.position[[index[name] for name in names]]


def joint_state_to_data(msg: Any, field: str = "joint_state") -> JointStateData:
    names = tuple(str(n) for n in msg.name)
    position = np.asarray(msg.position, dtype=float)
    velocity = np.asarray(msg.velocity, dtype=float)
    effort = np.asarray(msg.effort, dtype=float)
    if len(set(names)) != len(names):
        raise MessageFormatError(f"{field}.name", f"duplicate joint names {list(names)}")
    if position.size != len(names):
        raise MessageFormatError(f"{field}.position", f"{position.size} values for {len(names)} joint names")
    for label, values in (("velocity", velocity), ("effort", effort)):
        if values.size not in (0, len(names)):
            raise MessageFormatError(f"{field}.{label}", f"{values.size} values for {len(names)} joint names")
    if not np.all(np.isfinite(position)):
        raise MessageFormatError(f"{field}.position", "contains NaN or inf")
    return JointStateData(names, position, velocity, effort, time_to_seconds(msg.header.stamp))


def data_to_joint_state(names: Sequence[str], position: np.ndarray, velocity: np.ndarray | None = None,
                        effort: np.ndarray | None = None, stamp: float | Any = 0.0, frame_id: str = "") -> Any:
    from sensor_msgs.msg import JointState

    position = np.asarray(position, dtype=float).ravel()
    if position.size != len(names):
        raise MessageFormatError("position", f"{position.size} values for {len(names)} joint names")
    msg = JointState(header=make_header(frame_id, stamp), name=list(names), position=position.tolist())
    if velocity is not None:
        msg.velocity = np.asarray(velocity, dtype=float).ravel().tolist()
    if effort is not None:
        msg.effort = np.asarray(effort, dtype=float).ravel().tolist()
    return msg
