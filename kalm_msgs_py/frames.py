"""Camera frames and static transform trees: pure numpy, no ROS messages (`kalm_msgs_py.tf` converts tf2_msgs).

Frame names and axes follow REP 103 / REP 105 as realsense2_camera publishes them for a camera named `camera`:
`camera_link` (the body: x forward, y left, z up) -> `camera_color_frame` -> `camera_color_optical_frame`
(z forward, x right, y down), and `camera_link` -> `camera_depth_frame` -> `camera_depth_optical_frame`. The cell's
camera pose (the PoseStamped on camera/camera/pose, a hand-eye calibration's `camera_in_base`) is the pose of the
colour optical frame, the frame of the colour image and of the depth aligned to it.

tf2_ros has no pip wheel here, so chains are composed by `TransformTree` (tf2's static-transform semantics: one
parent per frame, a later transform of a child replaces the earlier one, time is ignored).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

# The optical frame's pose in its body frame (REP 103): optical x = -body y, optical y = -body z, optical z = body x.
# As a quaternion (x, y, z, w) = (-0.5, 0.5, -0.5, 0.5), the rotation realsense2_camera publishes.
OPTICAL_IN_BODY = np.array([[0.0, 0.0, 1.0, 0.0],
                            [-1.0, 0.0, 0.0, 0.0],
                            [0.0, -1.0, 0.0, 0.0],
                            [0.0, 0.0, 0.0, 1.0]])
COLOR_OPTICAL_SUFFIX = "_color_optical_frame"


def invert(matrix: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    inverse = np.eye(4)
    inverse[:3, :3] = matrix[:3, :3].T
    inverse[:3, 3] = -matrix[:3, :3].T @ matrix[:3, 3]
    return inverse


@dataclass(frozen=True)
class Transform:
    """`child`'s pose in `parent` (a 4x4 rigid matrix), as a geometry_msgs/TransformStamped carries it."""

    parent: str
    child: str
    matrix: np.ndarray
    stamp: float = 0.0  # s


@dataclass(frozen=True)
class CameraFrames:
    """realsense2_camera's frame names for the camera `name` (its `camera_name` parameter, default `camera`)."""

    name: str = "camera"

    @classmethod
    def of_color_optical(cls, frame: str) -> CameraFrames:
        """The frames of the camera whose colour optical frame is `frame` (`<name>_color_optical_frame`)."""
        if not frame.endswith(COLOR_OPTICAL_SUFFIX) or frame == COLOR_OPTICAL_SUFFIX:
            raise ValueError(f"camera frame '{frame}': expected <camera name>{COLOR_OPTICAL_SUFFIX}, "
                             "as realsense2_camera names it")
        return cls(frame[:-len(COLOR_OPTICAL_SUFFIX)])

    @property
    def link(self) -> str:
        return f"{self.name}_link"

    @property
    def color(self) -> str:
        return f"{self.name}_color_frame"

    @property
    def color_optical(self) -> str:
        return f"{self.name}{COLOR_OPTICAL_SUFFIX}"

    @property
    def depth(self) -> str:
        return f"{self.name}_depth_frame"

    @property
    def depth_optical(self) -> str:
        return f"{self.name}_depth_optical_frame"


def link_in_base(color_optical_in_base: np.ndarray, color_optical_in_link: np.ndarray = OPTICAL_IN_BODY) -> np.ndarray:
    """camera_link's pose in the base from a calibration of the colour optical frame and the optical frame's pose
    in camera_link: the optical rotation alone for the sim's camera, realsense2_camera's factory extrinsics
    (camera_link -> camera_color_optical_frame on its /tf_static) for a real one."""
    return np.asarray(color_optical_in_base, dtype=float) @ invert(np.asarray(color_optical_in_link, dtype=float))


def camera_transforms(color_optical_in_base: np.ndarray, base_frame: str, frames: CameraFrames = CameraFrames(),
                      stamp: float = 0.0) -> list[Transform]:
    """The static tree of a camera whose colour and depth share one optical centre (the simulator's camera):
    base -> link (the calibration), link -> colour / depth frame (identity), each -> its optical frame
    (`OPTICAL_IN_BODY`). The colour optical frame's pose in `base_frame` through this tree is
    `color_optical_in_base` itself."""
    identity = np.eye(4)
    return [Transform(base_frame, frames.link, link_in_base(color_optical_in_base), stamp),
            Transform(frames.link, frames.color, identity, stamp),
            Transform(frames.color, frames.color_optical, OPTICAL_IN_BODY.copy(), stamp),
            Transform(frames.link, frames.depth, identity, stamp),
            Transform(frames.depth, frames.depth_optical, OPTICAL_IN_BODY.copy(), stamp)]


def calibration_transforms(color_optical_in_base: np.ndarray, base_frame: str, frames: CameraFrames,
                           driver_tree: TransformTree | None, stamp: float = 0.0) -> list[Transform] | None:
    """What a real cell puts on /tf_static for a hand-eye calibration of the colour optical frame.

    With the camera driver's own tree (`driver_tree`: realsense2_camera's camera_link -> ... -> colour optical
    frame, its factory extrinsics), only base -> camera_link: a second parent for a frame the driver publishes
    would break the tree. None while the driver's chain is not (yet) known. Without a driver tree at all
    (`driver_tree` None: a driver that publishes no TF), the whole tree with nominal extrinsics."""
    if driver_tree is None:
        return camera_transforms(color_optical_in_base, base_frame, frames, stamp)
    optical_in_link = driver_tree.lookup(frames.link, frames.color_optical)
    if optical_in_link is None:
        return None
    return [Transform(base_frame, frames.link, link_in_base(color_optical_in_base, optical_in_link.matrix), stamp)]


class TransformTree:
    """Static transforms by child frame; `lookup` composes the chain between two frames of one tree."""

    def __init__(self, transforms: Iterable[Transform] = ()):
        self._parents: dict[str, Transform] = {}
        self.add(transforms)

    def add(self, transforms: Iterable[Transform]) -> None:
        for transform in transforms:
            self._parents[transform.child] = transform

    @property
    def frames(self) -> set[str]:
        return set(self._parents) | {t.parent for t in self._parents.values()}

    def _to_root(self, frame: str) -> tuple[str, np.ndarray, float]:
        """(root, frame's pose in the root, newest stamp on the way); a cycle ends the walk where it closes."""
        matrix, stamp, seen = np.eye(4), -np.inf, set()
        while frame in self._parents and frame not in seen:
            seen.add(frame)
            edge = self._parents[frame]
            matrix, stamp, frame = edge.matrix @ matrix, max(stamp, edge.stamp), edge.parent
        return frame, matrix, stamp

    def lookup(self, target: str, source: str) -> Transform | None:
        """`source`'s pose in `target` (parent `target`, child `source`), stamped with the newest transform of the
        chain; None when the two frames are not in one tree (or either is unknown)."""
        if target == source:
            return Transform(target, source, np.eye(4), 0.0)
        frames = self.frames
        if target not in frames or source not in frames:
            return None
        root_source, source_in_root, source_stamp = self._to_root(source)
        root_target, target_in_root, target_stamp = self._to_root(target)
        if root_source != root_target:
            return None
        stamp = max(source_stamp, target_stamp)
        return Transform(target, source, invert(target_in_root) @ source_in_root, 0.0 if stamp == -np.inf else stamp)
