"""Collision world: the Franka's SRDF-filtered self-collision, static boxes, and the depth scene as a coal octree.

Everything is one Pinocchio GeometryModel (robot geometries + obstacles on the universe joint), so a check is one
`pinocchio.computeCollisions` call. Robot-vs-obstacle pairs get `padding` as coal's security margin (a clearance
the path must keep); self-collision pairs use no margin. Optionally a configuration is also valid only with the
tool inside a workspace box (`workspace`), and the padding can be relaxed near a start configuration that lies
inside it (`relax_near`: an arm next to an object, as after a grasp, may move away from it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import coal
import numpy as np
import pinocchio as pin

from kalm_planner.description import FrankaModel
from kalm_planner.workspace import Workspace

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

    scene_points: (N, 3) finite occupied points in the base frame, turned into a coal octree of `scene_resolution`.
    workspace: when given, a configuration whose tool frame lies outside this box is invalid too.
    Not thread-safe (one GeometryData): build one world per request or per thread.
    """

    def __init__(self, franka: FrankaModel, boxes: Sequence[Box] = (), scene_points: np.ndarray | None = None,
                 scene_resolution: float = 0.02, padding: float = 0.0, self_collision: bool = True,
                 workspace: Workspace | None = None):
        if scene_resolution <= 0:
            raise ValueError(f"scene_resolution must be > 0, got {scene_resolution}")
        if padding < 0:
            raise ValueError(f"padding must be >= 0, got {padding}")
        self.workspace = workspace
        if workspace is not None:
            self._workspace_lower, self._workspace_upper = np.asarray(workspace.lower), np.asarray(workspace.upper)
        self._relaxed: pin.GeometryData | None = None  # zero-margin data for the start's escape zone
        self._escape_origins = np.zeros((0, 3))
        self._escape_distance = 0.0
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
            bad = ~np.isfinite(points).all(axis=1)
            if bad.any():
                raise ValueError(f"scene_points: {int(bad.sum())} of {len(points)} points are not finite "
                                 f"(the first is point {int(np.argmax(bad))})")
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
        colliding = pin.computeCollisions(self.model, self.data, self.geometry, self.geometry_data,
                                          np.asarray(q, dtype=float), True)
        if colliding and self._relaxed is not None and self._in_escape_zone():
            colliding = self._relaxed_collides(True)
        if colliding:
            return False
        return self.workspace is None or self._tool_inside()

    def _tool_inside(self) -> bool:
        """Whether the tool of the configuration last checked (its kinematics are in self.data) is in the box."""
        tool = pin.updateFramePlacement(self.model, self.data, self.franka.tool_frame_id).translation
        return bool(np.all(tool >= self._workspace_lower) and np.all(tool <= self._workspace_upper))

    def _link_origins(self) -> np.ndarray:
        """(8, 3): the 7 arm joints' frames and the tool of the configuration last checked."""
        tool = pin.updateFramePlacement(self.model, self.data, self.franka.tool_frame_id).translation
        return np.array([self.data.oMi[j].translation for j in range(1, 8)] + [tool])

    def _in_escape_zone(self) -> bool:
        moved = np.linalg.norm(self._link_origins() - self._escape_origins, axis=1).max()
        return bool(moved <= self._escape_distance)

    def _relaxed_collides(self, stop_at_first: bool) -> bool:
        """The unpadded check of the configuration last checked (its kinematics are in self.data)."""
        pin.updateGeometryPlacements(self.model, self.data, self.geometry, self._relaxed)
        return pin.computeCollisions(self.geometry, self._relaxed, stop_at_first)

    def _unpadded_data(self) -> pin.GeometryData:
        data = pin.GeometryData(self.geometry)
        for index in range(self._world_pairs_start, len(self.geometry.collisionPairs)):
            data.collisionRequests[index].security_margin = 0.0
        return data

    def unpadded_valid(self, q: np.ndarray) -> bool:
        """Whether q is free of every collision without the padding (the workspace is not checked)."""
        return not pin.computeCollisions(self.model, self.data, self.geometry, self._unpadded_data(),
                                         np.asarray(q, dtype=float), True)

    def relax_near(self, q_start: np.ndarray, distance: float) -> bool:
        """Check obstacles without the padding wherever no joint frame and not the tool has moved more than
        `distance` m from where it is at q_start, so that a start inside the padding (an arm next to an object)
        can plan out of it. Only when q_start is collision-free without the padding; returns whether it is."""
        if self.padding == 0 or distance <= 0 or not self.unpadded_valid(q_start):
            return False
        self._relaxed = self._unpadded_data()
        pin.computeCollisions(self.model, self.data, self.geometry, self.geometry_data,
                              np.asarray(q_start, dtype=float), True)  # leaves q_start's kinematics in self.data
        self._escape_origins = self._link_origins()
        self._escape_distance = float(distance)
        return True

    @property
    def relaxed(self) -> bool:
        return self._relaxed is not None

    def collisions(self, q: np.ndarray) -> list[Collision]:
        """Every colliding pair at q (for messages; slower than `is_valid`)."""
        pin.computeCollisions(self.model, self.data, self.geometry, self.geometry_data, np.asarray(q, dtype=float),
                              False)
        data = self.geometry_data
        if self._relaxed is not None and self._in_escape_zone():
            data = self._relaxed
            self._relaxed_collides(False)
        names = [g.name for g in self.geometry.geometryObjects]
        found = []
        for index, result in enumerate(data.collisionResults):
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
        text = ", ".join(str(c) for c in found[:3]) + (f" (+{len(found) - 3} more)" if len(found) > 3 else "")
        if self.workspace is not None and not self._tool_inside():  # collisions() left q's kinematics in data
            tool = self.data.oMf[self.franka.tool_frame_id].translation
            outside = (f"tool at {np.round(tool, 3).tolist()} outside the workspace {list(self.workspace.lower)}.."
                       f"{list(self.workspace.upper)}")
            text = f"{text}, {outside}" if text else outside
        return text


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
