"""A reference's symmetry under yaw, and the turn within it that registrations are given."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from kalm_perception.geometry import rigid, rotation_about_z
from kalm_perception.registration.clouds import ObjectCloud
from kalm_perception.registration.yaw import angle_between, yaw_of


@dataclass(frozen=True)
class YawSymmetry:
    """The reference looks the same turned about the vertical axis through `pivot` (reference frame) by any
    yaw (`order` 0) or by multiples of 360 / `order` degrees. Its yaw cannot be seen, so registrations are
    turned, within the symmetry, to the yaw nearest a prior (`canonical`): otherwise each demo and each view
    places the keypoints at an arbitrary turn, and the policy's keypoint frame turns with them."""

    pivot: np.ndarray
    order: int

    @property
    def label(self) -> str:
        return "any yaw" if self.order == 0 else f"{self.order}-fold"

    def turns(self) -> np.ndarray:
        step = np.radians(5.0) if self.order == 0 else 2 * np.pi / self.order
        return np.arange(0.0, 2 * np.pi - 1e-9, step)


def yaw_symmetry(cloud: ObjectCloud, min_fit: float = 0.7, max_outside: float = 0.04, max_conflict: float = 0.05,
                 near: float = 0.01, far: float = 0.015, colour: float = 0.3, pivot_search: float = 0.03,
                 pivot_step: float = 0.005, search_points: int = 1500) -> YawSymmetry | None:
    """The cloud's symmetry under yaw about a vertical axis, or None.

    Turned by a symmetry, at least `min_fit` of the points land within `near` of a point of similar colour, at
    most `max_conflict` within `near` of a point of another colour, and at most `max_outside` beyond the footprint
    (plus `far`). A turned point may land on nothing, on a side the demos saw little of; one that sticks out of the
    footprint, or lands on another colour, does not (a handle turned to the back, a cap off the top's centre).
    The defaults sit between the symmetric objects' fits of their turns and the asymmetric ones' (drawers,
    levers). Continuous: every 15-degree turn qualifies; else the quarter turns (4-fold; of the half turn, which
    follows, only the colours are asked, since the demos rarely see the back), the half turn (2-fold).

    The quarter turns' axis: where, within `pivot_search` of the footprint's middle (to `pivot_step / 2`, coarse
    to fine), they fit `search_points` of the points best. Not the middle itself, nor the centroid: the demos see
    some sides of an object more than others, which moves the centroid off the axis, and a scrap of what the
    object touched (a table's rim) moves the middle. The half turn is judged about the middle: a searched axis
    can make a drawer 2-fold (its top, most of what the demos saw, fits itself half-turned about an axis off the
    middle, and the front lands on the back, which no demo saw).
    """
    low, high = cloud.points[:, :2].min(axis=0), cloud.points[:, :2].max(axis=0)
    middle = np.r_[(low + high) / 2, cloud.points[:, 2].mean()]
    tree = cKDTree(cloud.points)
    sample = cloud.points[np.linspace(0, len(cloud.points) - 1, min(search_points, len(cloud.points))).astype(int)]

    def turned(points: np.ndarray, pivot: np.ndarray, degrees: int) -> np.ndarray:
        return (points - pivot) @ rotation_about_z(np.radians(degrees)).T + pivot

    def best_pivot(turns: tuple[int, ...]) -> np.ndarray:
        def misfit(pivot: np.ndarray) -> float:  # mean gap, capped at `near`: least at the axis itself
            return max(float(np.mean(np.minimum(tree.query(turned(sample, pivot, t), distance_upper_bound=near)[0],
                                                near))) for t in turns)

        best = middle
        for step, reach in ((2 * pivot_step, pivot_search), (pivot_step / 2, pivot_step)):  # coarse, then fine
            offsets = np.arange(-reach, reach + 1e-9, step)
            pivots = [best + [dx, dy, 0.0] for dx in offsets for dy in offsets]
            best = pivots[int(np.argmin([misfit(pivot) for pivot in pivots]))]
        return best

    def qualifies(degrees: int, pivot: np.ndarray, fit: bool = True) -> bool:
        points = turned(cloud.points, pivot, degrees)
        gap, nearest = tree.query(points)
        alike = np.linalg.norm(cloud.colors[nearest] - cloud.colors, axis=1) < colour
        outside = np.any((points[:, :2] < low - far) | (points[:, :2] > high + far), axis=1)
        return (not fit or float(np.mean((gap < near) & alike)) >= min_fit) and \
            float(np.mean((gap < near) & ~alike)) <= max_conflict and float(outside.mean()) <= max_outside

    quarter = best_pivot((90, 270))
    if all(qualifies(degrees, quarter) for degrees in range(15, 360, 15)):
        return YawSymmetry(quarter, 0)
    if qualifies(90, quarter) and qualifies(270, quarter) and qualifies(180, quarter, fit=False):
        return YawSymmetry(quarter, 4)
    return YawSymmetry(middle, 2) if qualifies(180, middle) else None


def canonical(T: np.ndarray, symmetry: YawSymmetry, prefer_yaw: float) -> np.ndarray:
    """T turned about the symmetry axis by the symmetry's turn that brings its yaw nearest `prefer_yaw`. Every
    such turn looks the same, so no cue (a contact, a yaw window) can prefer one; a contact cue off the axis
    moves with the turn and is not held to."""
    return min(symmetric_poses(T, symmetry), key=lambda option: float(angle_between(yaw_of(option[:3, :3]),
                                                                                 prefer_yaw)))


def symmetric_poses(T: np.ndarray, symmetry: YawSymmetry) -> list[np.ndarray]:
    """T composed with each of the symmetry's turns (T itself first): the poses that look the same as T."""
    return [T @ rigid(rotation_about_z(turn), symmetry.pivot - rotation_about_z(turn) @ symmetry.pivot)
            for turn in symmetry.turns()]
