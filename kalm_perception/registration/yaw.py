"""Yaw-only poses (objects rest on the table) and the yaw and position windows the demos give the search."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kalm_perception.geometry import rigid, rotation_about_z


def angle_between(a: float | np.ndarray, b: float | np.ndarray) -> np.ndarray:
    """|a - b| wrapped to [0, pi] (rad; scalars or arrays)."""
    return np.abs((np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi)


def yaw_of(R: np.ndarray) -> float:
    return float(np.arctan2(R[1, 0], R[0, 0]))


@dataclass(frozen=True)
class YawWindow:
    """Admissible registrations: yaw within `half_width` (rad) of `centre` (rad). Callable on one transform, and
    on many yaws at once (the search grid)."""

    centre: float
    half_width: float

    def allows(self, yaws: np.ndarray) -> np.ndarray:
        return angle_between(yaws, self.centre) <= self.half_width

    def __call__(self, T: np.ndarray) -> bool:
        return bool(self.allows(np.array([yaw_of(T[:3, :3])]))[0])


def yaw_window(yaws_deg: list[float], margin_deg: float, min_yaws: int = 3) -> YawWindow | None:
    """The yaws within `margin_deg` of the range `yaws_deg` spans (circular); None when that leaves every yaw
    open, when margin_deg < 0, or with fewer than `min_yaws` yaws (too few demos registered to bound the turn)."""
    if margin_deg < 0 or len(yaws_deg) < min_yaws:
        return None
    yaws = np.radians(np.asarray(yaws_deg, dtype=float))
    centre = float(np.angle(np.exp(1j * yaws).mean()))
    half_width = float(angle_between(yaws, centre).max()) + np.radians(margin_deg)
    return None if half_width >= np.pi else YawWindow(centre, half_width)


def position_window(positions: list[list[float]], margin: float, min_positions: int = 3
                    ) -> tuple[np.ndarray, float] | None:
    """`register`'s `near` for run time: the centre of the demos' object positions and the farthest of them
    from it plus `margin`; None when margin < 0 or with fewer than `min_positions` positions."""
    if margin < 0 or len(positions) < min_positions:
        return None
    xyz = np.asarray(positions, dtype=float)
    centre = xyz.mean(axis=0)
    return centre, float(np.linalg.norm(xyz[:, :2] - centre[:2], axis=1).max()) + margin


def upright(T: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """Nearest yaw-only transform to T that maps `pivot` to the same place."""
    R = rotation_about_z(yaw_of(T[:3, :3]))
    target = T[:3, :3] @ pivot + T[:3, 3]
    return rigid(R, target - R @ pivot)


def yaw_rotations(yaws: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations about world z, one per yaw (rotation_about_z for many at once)."""
    c, s = np.cos(yaws), np.sin(yaws)
    R = np.zeros((len(yaws), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


def yaw_placements(yaws: np.ndarray, centres: np.ndarray, pivot: np.ndarray, base: np.ndarray | None = None
                   ) -> np.ndarray:
    """(len(yaws) * len(centres), 4, 4) transforms turning by each yaw (after `base`'s rotation) and putting
    `pivot` at each centre, yaw-major: all placements of the search grids at once."""
    R = yaw_rotations(yaws)
    if base is not None:
        R = R @ base
    transforms = np.zeros((len(yaws), len(centres), 4, 4))
    transforms[:, :, :3, :3] = R[:, None]
    transforms[:, :, :3, 3] = centres[None] - (R @ pivot)[:, None]
    transforms[:, :, 3, 3] = 1.0
    return transforms.reshape(-1, 4, 4)
