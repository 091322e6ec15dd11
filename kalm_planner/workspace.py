"""The cell's workspace box: where the tool may go, and near which the keypoints it works on must lie.

The one definition of the box (numpy only, so the policy node can check keypoints without importing the
planner's kinematics): the planner checks candidate poses against it (`workspace_lower` / `workspace_upper`),
the bridges' safety layer every executed tool position, and the policy and the planner refuse keypoints beyond it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

# Keypoints lie on objects, not on the tool: one at the foot of an object on the table, or on its far side, may
# sit a little outside the tool's box. The margin only has to catch gross errors (a wrong unit, frame or sensor).
KEYPOINT_MARGIN = 0.1  # m


@dataclass(frozen=True)
class Workspace:
    """Axis-aligned box (robot base frame, metres) that every tool pose of an execution must stay in."""

    lower: tuple[float, float, float] = (-0.3, -0.8, 0.005)
    upper: tuple[float, float, float] = (1.0, 0.8, 1.2)

    def __post_init__(self) -> None:
        lower, upper = np.asarray(self.lower, dtype=float), np.asarray(self.upper, dtype=float)
        if lower.shape != (3,) or upper.shape != (3,) or not np.all(np.isfinite(np.r_[lower, upper])):
            raise ValueError(f"workspace: lower {self.lower} and upper {self.upper} must be 3 finite numbers each")
        if np.any(lower >= upper):
            raise ValueError(f"workspace: lower {self.lower} must be below upper {self.upper} on every axis")

    def first_outside(self, positions: np.ndarray, margin: float = 0.0) -> int:
        """Index of the first position (N, 3) outside the box grown by `margin` m, or not finite; -1 if none."""
        positions = np.asarray(positions, dtype=float).reshape(-1, 3)
        lower, upper = np.asarray(self.lower) - margin, np.asarray(self.upper) + margin
        outside = ~np.all(np.isfinite(positions) & (positions >= lower) & (positions <= upper), axis=1)
        return int(np.argmax(outside)) if outside.any() else -1

    def keypoint_outside(self, positions: np.ndarray, found: np.ndarray | None = None) -> str:
        """'' when every keypoint (those marked `found`, if given) lies within KEYPOINT_MARGIN of the box, else a
        one-line message naming the first that does not by its index."""
        positions = np.asarray(positions, dtype=float).reshape(-1, 3)
        rows = np.arange(len(positions)) if found is None else np.flatnonzero(np.asarray(found, dtype=bool))
        outside = self.first_outside(positions[rows], KEYPOINT_MARGIN)
        if outside < 0:
            return ""
        index = int(rows[outside])
        x, y, z = positions[index]
        return (f"keypoint {index} at ({x:.4g}, {y:.4g}, {z:.4g}) m is outside the workspace {list(self.lower)}.."
                f"{list(self.upper)} m (base frame, {KEYPOINT_MARGIN} m margin)")


def workspace_parameters(declare: Callable[..., Any]) -> Workspace:
    """The box from a node's `workspace_lower` / `workspace_upper` parameters (`declare(name, default,
    description)`: kalm_runtime.node_runtime.declare bound to the node); the planner and the policy declare both."""
    return Workspace(
        tuple(declare("workspace_lower", list(Workspace.lower), "lower corner (m, base frame) of the cell's "
                      f"workspace box: execution tool poses stay in it, keypoints within {KEYPOINT_MARGIN} m of it")),
        tuple(declare("workspace_upper", list(Workspace.upper), "upper corner (m, base frame) of the cell's "
                      "workspace box")))
