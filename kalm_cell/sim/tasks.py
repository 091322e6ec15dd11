"""The five tasks of the simulated cell: which object, where it stands, what counts as success.

Objects are Meta-World's models (installed `metaworld` package, used as data). Each object keeps Meta-World's
own axes: its front (handle, button) faces -y. The object's root frame O sits on the table top; its world yaw is
`nominal_yaw` (-90 deg: the front faces the robot at the origin) plus the randomised offset.

Success checks follow Meta-World's (same quantities, thresholds stated per task), but read the articulation joint
directly; Meta-World's own joint limits are soft enough that its objects travel past them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DRAWER_TRAVEL = 0.16  # m, drawer slide range
BUTTON_TRAVEL = 0.06  # m, button slide range
LEVER_TRAVEL = np.pi / 2  # rad, lever from horizontal to vertical


@dataclass(frozen=True)
class ObjectModel:
    """A Meta-World object model and the extra names the cell needs on it."""

    name: str  # Meta-World asset stem: objects/assets/<name>.xml and <name>_dependencies.xml
    joint: str  # the articulation (drawer slide, button slide, lever hinge)
    joint_range: tuple[float, float]  # enforced range (replaces Meta-World's)
    sites: tuple[tuple[str, str, tuple[float, float, float]], ...]  # (site, body, position in body)
    mount_height: float = 0.0  # body origin above the table top
    mount_euler: tuple[float, float, float] = (0.0, 0.0, 0.0)  # body orientation inside O (xyz, rad)


DRAWER = ObjectModel(
    name="drawer", joint="goal_slidey", joint_range=(-DRAWER_TRAVEL, 0.0),
    sites=(("handle", "drawer_link", (0.0, -0.15, 0.0)),))
BUTTON_SIDE = ObjectModel(
    name="buttonbox", joint="btnbox_joint", joint_range=(-BUTTON_TRAVEL, 0.0),
    sites=(("button", "button", (0.0, -0.1935, 0.0)),), mount_height=0.12)
BUTTON_TOP = ObjectModel(
    name="buttonbox", joint="btnbox_joint", joint_range=(-BUTTON_TRAVEL, 0.0),
    sites=(("button", "button", (0.0, -0.1935, 0.0)),), mount_height=0.12, mount_euler=(-np.pi / 2, 0.0, 0.0))
LEVER = ObjectModel(
    name="lever", joint="LeverAxis", joint_range=(-LEVER_TRAVEL, 0.0),
    sites=(("handle", "lever_link1", (0.0, -0.2, 0.0)), ("hinge", "lever_link1", (0.0, 0.0, 0.0))))


@dataclass(frozen=True)
class TaskSpec:
    """One task: object, nominal placement, randomisation ranges, start articulation and success check."""

    name: str
    text: str  # the task description d given to the method
    object: ObjectModel
    nominal_xy: tuple[float, float]  # O's origin on the table, robot base frame (m)
    xy_range: tuple[float, float] = (0.08, 0.12)  # uniform +- offsets (m)
    yaw_range: float = np.radians(30.0)  # uniform +- yaw offset (rad)
    nominal_yaw: float = -np.pi / 2
    initial_joint: float = 0.0  # articulation at reset
    keypoint_site: str = "handle"  # the oracle keypoint the camera must see (occlusion check)
    camera_target_height: float = 0.1  # the scene camera looks at O + this height
    success_threshold: float = 0.0  # in units of `progress_quantity`

    def progress_quantity(self, joint_position: float) -> float:
        """The task's articulation measure: drawer opening (m), button depth (m) or lever angle (rad)."""
        return float(-joint_position)

    def success(self, joint_position: float) -> bool:
        quantity = self.progress_quantity(joint_position)
        if self.name == "drawer-close":
            return quantity <= self.success_threshold
        if self.name == "lever-pull":
            return abs(quantity - LEVER_TRAVEL) <= self.success_threshold
        return quantity >= self.success_threshold

    def progress(self, joint_position: float) -> float:
        """Articulation progress in [0, 1] towards the goal."""
        quantity = self.progress_quantity(joint_position)
        low, high = self.object.joint_range
        travel = high - low
        value = 1.0 - quantity / -self.initial_joint if self.name == "drawer-close" else quantity / travel
        return float(np.clip(value, 0.0, 1.0))


TASKS: dict[str, TaskSpec] = {
    spec.name: spec for spec in (
        # Meta-World drawer-open-v3: handle within 3 cm of fully open.
        TaskSpec("drawer-open", "open the drawer", DRAWER, nominal_xy=(0.82, 0.0), xy_range=(0.05, 0.12),
                 success_threshold=DRAWER_TRAVEL - 0.03),
        # Meta-World drawer-close-v3: starts 0.15 m open; success when within ~3 cm of closed.
        TaskSpec("drawer-close", "close the drawer", DRAWER, nominal_xy=(0.74, 0.0), xy_range=(0.06, 0.12),
                 initial_joint=-0.15,
                 success_threshold=0.03),
        # Meta-World button-press-v3 (the paper's ButtonSide): button pressed to within 2 cm of its stop.
        TaskSpec("button-side", "press the button from the side", BUTTON_SIDE, nominal_xy=(0.78, 0.0),
                 keypoint_site="button", success_threshold=BUTTON_TRAVEL - 0.02, camera_target_height=0.12),
        # Meta-World button-press-topdown-v3: the same, pressing down.
        TaskSpec("button-top", "press the button from the top", BUTTON_TOP, nominal_xy=(0.56, 0.0),
                 keypoint_site="button", success_threshold=BUTTON_TRAVEL - 0.02, camera_target_height=0.2),
        # Meta-World lever-pull-v3: lever within pi/24 of vertical.
        TaskSpec("lever-pull", "pull the lever up", LEVER, nominal_xy=(0.78, 0.10), xy_range=(0.05, 0.12),
                 success_threshold=np.pi / 24, camera_target_height=0.25),
    )
}


def task_spec(name: str) -> TaskSpec:
    """The task called `name`, or a ValueError that lists the known tasks."""
    if name not in TASKS:
        raise ValueError(f"unknown task '{name}' (known tasks: {', '.join(TASKS)})")
    return TASKS[name]
