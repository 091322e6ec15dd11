"""The five Meta-World v3 tasks of the paper's Table 1, one registry of records (`TASKS`): each names its env,
its object, its oracle keypoints (points fixed on the task XML's bodies), the stock observation's object point and
the stock success check, all expressed in the object's own frame so that they stay right when the object is
rotated on the table. A sixth task is one more record.

The stock v3 envs assume an axis-aligned object: their observed "object position" adds a world-frame offset to a
body origin, and their success checks compare against world-frame targets (drawer-open: handle within 3 cm of a
goal offset along -y). Here the same offsets and targets are applied in the object frame (origin = the object's
root body, yaw-only rotation about world z), which equals the stock definition exactly when yaw = 0
(tests/kalm_envs/metaworld check this step by step against the env's own flag).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

Vector = tuple[float, float, float]


@dataclass(frozen=True)
class KeypointSpec:
    """An oracle keypoint: a point fixed on a body of the task XML (offset in that body's frame)."""

    label: str
    body: str
    offset: Vector = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class MetaWorldTask:
    """One Meta-World task under the paper's protocol."""

    name: str  # our short name, e.g. "drawer-open"
    env_name: str  # Meta-World v3 env, e.g. "drawer-open-v3"
    paper_name: str  # column name in the paper's Table 1
    paper_kalm: tuple[float, float]  # the paper's KALM success % (mean, sd over 3 seeds)
    object_body: str  # root body that is translated and rotated on the table
    keypoints: tuple[KeypointSpec, ...]
    # object-frame position of the point the stock observation reports as "the object" (obs[4:7])
    stock_object: Callable[[ObjectFrame], np.ndarray]
    # the stock success check, with its targets in the object frame
    success: Callable[[ObjectFrame], bool]


class ObjectFrame:
    """Positions of a task's bodies and sites expressed in the object's frame (origin + yaw about world z)."""

    def __init__(self, data, origin: np.ndarray, yaw: float):
        self.data = data
        self.origin = np.asarray(origin, dtype=float)
        cos, sin = np.cos(yaw), np.sin(yaw)
        self.rotation = np.array([[cos, -sin, 0.0], [sin, cos, 0.0], [0.0, 0.0, 1.0]])

    def to_local(self, world_point: np.ndarray) -> np.ndarray:
        return self.rotation.T @ (np.asarray(world_point, dtype=float) - self.origin)

    def to_world(self, local_point: np.ndarray) -> np.ndarray:
        return self.origin + self.rotation @ np.asarray(local_point, dtype=float)

    def body(self, name: str) -> np.ndarray:
        return self.to_local(self.data.body(name).xpos)

    def site(self, name: str) -> np.ndarray:
        return self.to_local(self.data.site(name).xpos)

    def joint(self, name: str) -> float:
        return float(self.data.joint(name).qpos[0])


# Drawer (sawyer_drawer.xml, objects/assets/drawer.xml). drawer_link slides along its -y (joint goal_slidey).
DRAWER_HANDLE = (0.0, -0.16, 0.0)  # handle front centre on drawer_link (stock obs offset; PLATFORM.md)
DRAWER_KEYPOINTS = (
    KeypointSpec("handle_centre", "drawer_link", DRAWER_HANDLE),
    KeypointSpec("handle_left_end", "drawer_link", (-0.05, -0.16, 0.0)),
    KeypointSpec("handle_right_end", "drawer_link", (0.05, -0.16, 0.0)),
    KeypointSpec("drawer_front_top", "drawer_link", (0.0, -0.09, 0.06)),
    KeypointSpec("case_top_front_left", "drawercase_link", (-0.11, -0.1, 0.084)),
    KeypointSpec("case_top_front_right", "drawercase_link", (0.11, -0.1, 0.084)),
)


def _drawer_open_object(frame: ObjectFrame) -> np.ndarray:
    return frame.body("drawer_link") + np.array(DRAWER_HANDLE)


def _drawer_open_success(frame: ObjectFrame) -> bool:
    # stock: |handle - (obj_init_pos + [0, -0.16 - maxDist, 0.09])| <= 0.03, maxDist = 0.2
    target = np.array([0.0, -0.16 - 0.2, 0.09])
    return bool(np.linalg.norm(_drawer_open_object(frame) - target) <= 0.03)


def _drawer_close_object(frame: ObjectFrame) -> np.ndarray:
    return frame.body("drawer_link") + np.array([0.0, -0.16, 0.05])


def _drawer_close_success(frame: ObjectFrame) -> bool:
    # stock: |obj - (obj_init_pos + [0, -0.16, 0.09])| <= TARGET_RADIUS + 0.015, TARGET_RADIUS = 0.05
    target = np.array([0.0, -0.16, 0.09])
    return bool(np.linalg.norm(_drawer_close_object(frame) - target) <= 0.05 + 0.015)


# Button box (objects/assets/buttonbox.xml): the button slides along the box's -y; sites buttonStart and hole on
# the box. In button-press-topdown the box is turned -90 deg about x, so the same local points face up.
BUTTON_KEYPOINTS = (
    KeypointSpec("button_face_centre", "box", (0.0, -0.1935, 0.0)),  # = site buttonStart
    KeypointSpec("button_rim_left", "box", (-0.043, -0.1935, 0.0)),
    KeypointSpec("button_rim_right", "box", (0.043, -0.1935, 0.0)),
    KeypointSpec("button_rim_top", "box", (0.0, -0.1935, 0.043)),
    KeypointSpec("box_front_top_left", "box", (-0.12, -0.09, 0.12)),
    KeypointSpec("box_front_top_right", "box", (0.12, -0.09, 0.12)),
)


def _button_side_object(frame: ObjectFrame) -> np.ndarray:
    return frame.body("button") + np.array([0.0, -0.193, 0.0])


def _button_side_success(frame: ObjectFrame) -> bool:
    # stock: |hole_y - obj_y| <= 0.02
    return bool(abs(frame.site("hole")[1] - _button_side_object(frame)[1]) <= 0.02)


def _button_top_object(frame: ObjectFrame) -> np.ndarray:
    return frame.body("button") + np.array([0.0, 0.0, 0.193])


def _button_top_success(frame: ObjectFrame) -> bool:
    # stock: |hole_z - obj_z| <= 0.024
    return bool(abs(frame.site("hole")[2] - _button_top_object(frame)[2]) <= 0.024)


# Lever (objects/assets/lever.xml): lever_link1 hinges about its x axis (joint LeverAxis); site leverStart at the
# handle. The stock success already reads the joint angle, so it needs no change for rotated objects.
LEVER_KEYPOINTS = (
    KeypointSpec("lever_handle", "lever_link1", (0.0, -0.2, 0.0)),  # = site leverStart
    KeypointSpec("lever_rod_middle", "lever_link1", (0.0, -0.1, 0.0)),
    KeypointSpec("lever_axis", "lever_link1", (0.0, 0.0, 0.0)),
    KeypointSpec("base_top_front", "lever", (0.0, -0.083, 0.25)),
    KeypointSpec("base_foot_front_left", "lever", (-0.05, -0.092, 0.026)),
    KeypointSpec("base_foot_front_right", "lever", (0.05, -0.092, 0.026)),
)


def _lever_object(frame: ObjectFrame) -> np.ndarray:
    return frame.site("leverStart")


def _lever_success(frame: ObjectFrame) -> bool:
    # stock: |(-LeverAxis) - pi/2| <= pi/24
    return bool(abs(-frame.joint("LeverAxis") - np.pi / 2.0) <= np.pi / 24.0)


TASKS: dict[str, MetaWorldTask] = {
    spec.name: spec
    for spec in (
        MetaWorldTask("drawer-open", "drawer-open-v3", "DrawerOpen", (77.00, 2.94), "drawer", DRAWER_KEYPOINTS,
                 _drawer_open_object, _drawer_open_success),
        MetaWorldTask("drawer-close", "drawer-close-v3", "DrawerClose", (92.33, 0.47), "drawer", DRAWER_KEYPOINTS,
                 _drawer_close_object, _drawer_close_success),
        MetaWorldTask("button-side", "button-press-v3", "ButtonSide", (79.67, 1.25), "box", BUTTON_KEYPOINTS,
                 _button_side_object, _button_side_success),
        MetaWorldTask("button-top", "button-press-topdown-v3", "ButtonTop", (97.33, 0.47), "box", BUTTON_KEYPOINTS,
                 _button_top_object, _button_top_success),
        MetaWorldTask("lever-pull", "lever-pull-v3", "LeverPull", (61.67, 6.13), "lever", LEVER_KEYPOINTS,
                 _lever_object, _lever_success),
    )
}


def task_spec(name: str) -> MetaWorldTask:
    """Look a task up by our short name or by its Meta-World env name."""
    for spec in TASKS.values():
        if name in (spec.name, spec.env_name):
            return spec
    raise ValueError(f"unknown Meta-World task '{name}' (known: {', '.join(TASKS)})")
