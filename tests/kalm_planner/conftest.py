"""Shared fixtures of the planner tests: the FR3 model and straight tool-path candidates."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from kalm_planner.description import FrankaModel, load_franka

# Tool z pointing down (fingers towards the table), tool x along base x.
DOWN = np.diag([1.0, -1.0, -1.0])


@dataclass
class Candidate:
    poses: np.ndarray
    gripper: np.ndarray


def tool_pose(position, rotation=DOWN) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = position
    return pose


def line_candidate(start, end, count: int = 48, rotation=DOWN) -> Candidate:
    """A candidate whose tool moves in a straight line from start to end, orientation fixed."""
    poses = np.stack([tool_pose(p, rotation) for p in np.linspace(start, end, count)])
    return Candidate(poses, np.ones(count))


@pytest.fixture(scope="session")
def franka() -> FrankaModel:
    return load_franka()
