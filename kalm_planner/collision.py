"""Collision world: the Franka's SRDF-filtered self-collision, static boxes, and the depth scene as a coal octree.

Everything is one Pinocchio GeometryModel (robot geometries + obstacles on the universe joint), so a check is one
`pinocchio.computeCollisions` call. Robot-vs-obstacle pairs get `padding` as coal's security margin (a clearance
the path must keep); self-collision pairs use no margin.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import coal
import numpy as np
import pinocchio as pin

from kalm_planner.description import FrankaModel

# Geometries on these joints (panda_link0 on the universe, panda_link1 spinning about the base's vertical axis)
# sit on the support surface by construction, so they are not checked against boxes marked `support`.
BASE_JOINTS = (0, 1)


@dataclass(frozen=True)
class Box:
    """An oriented box obstacle in the robot base frame (metres)."""

    name: str
    center: np.ndarray
    size: np.ndarray  # full edge lengths
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    support: bool = False  # the surface the robot stands on: not checked against the base links

    def __post_init__(self) -> None:
        for attribute, shape in (("center", (3,)), ("size", (3,)), ("rotation", (3, 3))):
            value = np.asarray(getattr(self, attribute), dtype=float)
            if value.shape != shape or not np.all(np.isfinite(value)):
                raise ValueError(f"box '{self.name}'.{attribute}: expected {shape} finite values, got {value}")
            object.__setattr__(self, attribute, value)
        if np.any(self.size <= 0):
            raise ValueError(f"box '{self.name}'.size: every edge must be > 0, got {self.size}")

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        local = (np.asarray(points, dtype=float) - self.center) @ self.rotation
        return np.all(np.abs(local) <= self.size / 2 + margin, axis=-1)


@dataclass(frozen=True)
class Collision:
    first: str
    second: str

    def __str__(self) -> str:
        return f"{self.first} vs {self.second}"


class CollisionWorld:
    """Validity of arm configurations (URDF joint order) against itself, boxes and an optional point scene.

    scene_points: (N, 3) occupied points in the base frame, turned into a coal octree of `scene_resolution`.
    Not thread-safe (one GeometryData): build one world per request or per thread.
    """

    def __init__(self, franka: FrankaModel, boxes: Sequence[Box] = (), scene_points: np.ndarray | None = None,
                 scene_resolution: float = 0.02, padding: float = 0.0, self_collision: bool = True):
        if scene_resolution <= 0:
            raise ValueError(f"scene_resolution must be > 0, got {scene_resolution}")
        if padding < 0:
            raise ValueError(f"padding must be >= 0, got {padding}")
        self.franka = franka
        self.model = franka.model
        self.data = self.model.createData()
        self.boxes = tuple(boxes)
        self.padding = padding
        self.geometry = franka.collision_model.copy()
        robot_ids = range(len(self.geometry.geometryObjects))
        if not self_collision:
            self.geometry.removeAllCollisionPairs()
        self._world_pairs_start = len(self.geometry.collisionPairs)
        for box in self.boxes:
            placement = pin.SE3(box.rotation, box.center)
            obstacle = self.geometry.addGeometryObject(
                pin.GeometryObject(f"box:{box.name}", 0, placement, coal.Box(*box.size)))
            self._pair_with_robot(obstacle, robot_ids, skip_base=box.support)
        self.scene_point_count = 0
        if scene_points is not None and len(scene_points):
            points = np.ascontiguousarray(np.asarray(scene_points, dtype=float).reshape(-1, 3))
            octree = coal.makeOctree(points, scene_resolution)
            self.scene_point_count = len(points)
            obstacle = self.geometry.addGeometryObject(
                pin.GeometryObject("scene", 0, pin.SE3.Identity(), octree))
            self._pair_with_robot(obstacle, robot_ids, skip_base=False)
        self.geometry_data = pin.GeometryData(self.geometry)
        for index in range(self._world_pairs_start, len(self.geometry.collisionPairs)):
            self.geometry_data.collisionRequests[index].security_margin = padding
        self.checks = 0

    def _pair_with_robot(self, obstacle: int, robot_ids: range, skip_base: bool) -> None:
        for robot_id in robot_ids:
            if skip_base and self.geometry.geometryObjects[robot_id].parentJoint in BASE_JOINTS:
                continue
            if self.geometry.geometryObjects[robot_id].parentJoint == 0:
                continue  # the fixed base never moves: a box around it would make every state invalid
            self.geometry.addCollisionPair(pin.CollisionPair(robot_id, obstacle))

    def is_valid(self, q: np.ndarray) -> bool:
        self.checks += 1
        return not pin.computeCollisions(self.model, self.data, self.geometry, self.geometry_data,
                                         np.asarray(q, dtype=float), True)

    def collisions(self, q: np.ndarray) -> list[Collision]:
        """Every colliding pair at q (for messages; slower than `is_valid`)."""
        pin.computeCollisions(self.model, self.data, self.geometry, self.geometry_data, np.asarray(q, dtype=float),
                              False)
        names = [g.name for g in self.geometry.geometryObjects]
        found = []
        for index, result in enumerate(self.geometry_data.collisionResults):
            if result.isCollision():
                pair = self.geometry.collisionPairs[index]
                found.append(Collision(names[pair.first], names[pair.second]))
        return found

    def first_invalid(self, path: np.ndarray, max_step: float = 0.01) -> tuple[int, np.ndarray] | None:
        """A configuration in collision along the piecewise-linear joint path, densely interpolated so no joint
        moves more than `max_step` rad between checks: (segment index, q), or None when the whole path is free.

        The samples are visited coarse to fine (every 16th first, then the ones between), so a blocked path is
        usually found after a few checks; a free path costs every check either way.
        """
        samples, segments = interpolate(path, max_step)
        for index in coarse_to_fine(len(samples)):
            if not self.is_valid(samples[index]):
                return int(segments[index]), samples[index]
        return None

    def describe(self, q: np.ndarray) -> str:
        found = self.collisions(q)
        return ", ".join(str(c) for c in found[:3]) + (f" (+{len(found) - 3} more)" if len(found) > 3 else "")


def interpolate(path: np.ndarray, max_step: float) -> tuple[np.ndarray, np.ndarray]:
    """Samples (N, 7) of the piecewise-linear path, endpoints included, no joint moving more than max_step
    between neighbours, and the segment index of each sample."""
    path = np.asarray(path, dtype=float)
    samples, segments = [path[:1]], [np.zeros(1, dtype=int)]
    for segment, (a, b) in enumerate(zip(path[:-1], path[1:], strict=True)):
        steps = max(1, int(np.ceil(np.abs(b - a).max() / max_step)))
        samples.append(a + np.outer(np.arange(1, steps + 1) / steps, b - a))
        segments.append(np.full(steps, segment))
    return np.concatenate(samples), np.concatenate(segments)


def coarse_to_fine(count: int, coarsest: int = 16) -> np.ndarray:
    """A permutation of range(count): every `coarsest`-th index, then the midpoints between them, and so on."""
    indices = np.arange(count)
    order, stride = [indices[::coarsest]], coarsest
    while stride > 1:
        order.append(indices[stride // 2::stride])
        stride //= 2
    return np.concatenate(order)
