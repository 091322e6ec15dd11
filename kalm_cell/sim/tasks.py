"""The registry of sim-cell tasks: one `TaskSpec` record per task, everything else reads `TASKS`.

A record holds the task's object, nominal placement and randomisation ranges, its start articulation, its success
goal and its scripted expert (kalm_cell/sim/expert_scripts.py). The CLI's task choices (`kalm record/demo/run
--task`, `kalm bench cell --tasks`, where `all` is every registered task), the sim bridge's `task` parameter,
`SimCell` and the experts all derive from it: adding a task is one `register_task(TaskSpec(...))` here plus its
expert.

Objects are Meta-World's models (installed `metaworld` package, used as data). Each object keeps Meta-World's
own axes: its front (handle, button) faces -y. The object's root frame O sits on the table top; its world yaw is
`nominal_yaw` (-90 deg: the front faces the robot at the origin) plus the randomised offset.

Success checks follow Meta-World's (same quantities, thresholds stated per task), but read the articulation joint
directly; Meta-World's own joint limits are soft enough that its objects travel past them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from kalm_cell.sim.expert_scripts import Waypoint, button_side, button_top, drawer_close, drawer_open, lever_pull

if TYPE_CHECKING:
    from kalm_cell.sim.cell import SimCell

DRAWER_TRAVEL = 0.16  # m, drawer slide range
BUTTON_TRAVEL = 0.06  # m, button slide range
LEVER_TRAVEL = np.pi / 2  # rad, lever from horizontal to vertical
DEFAULT_TASK = "drawer-open"
Expert = Callable[["SimCell"], list[Waypoint]]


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


@dataclass(frozen=True, kw_only=True)
class TaskSpec:
    """One cell task: object, nominal placement, randomisation ranges, start articulation, goal and expert.

    Success and progress are read on the articulation measure q = `progress_quantity(joint)`: success when q is
    within `tolerance` of `goal`, or past it (away from the start) when `past_goal_succeeds`; progress runs
    linearly from q at reset (0) to `goal` (1). `describe(q)` says, in the task's own `measure` and `unit`, where
    q stands against that condition and by how much it misses it (a failed trial's reason).
    """

    name: str
    text: str  # the task description d given to the method
    object: ObjectModel
    expert: Expert  # the scripted expert: its tool waypoints in O for the cell's current scene
    nominal_xy: tuple[float, float]  # O's origin on the table, robot base frame (m)
    goal: float  # q at the goal: drawer opening (m), button depth (m) or lever angle (rad)
    tolerance: float = 0.0  # |q - goal| that still counts as success
    past_goal_succeeds: bool = True  # False: overshooting the goal by more than `tolerance` fails (the lever)
    xy_range: tuple[float, float] = (0.08, 0.12)  # uniform +- offsets (m)
    yaw_range: float = np.radians(30.0)  # uniform +- yaw offset (rad)
    nominal_yaw: float = -np.pi / 2
    initial_joint: float = 0.0  # articulation at reset
    keypoint_site: str = "handle"  # the oracle keypoint the camera must see (occlusion check)
    camera_target_height: float = 0.1  # the scene camera looks at O + this height
    measure: str = "articulation"  # what q is, for people: "drawer opening", "lever angle"
    unit: str = "m"  # q's unit: "m", or "deg" for a q in radians shown in degrees

    def progress_quantity(self, joint_position: float) -> float:
        """The task's articulation measure q: drawer opening (m), button depth (m) or lever angle (rad)."""
        return float(-joint_position)

    @property
    def start(self) -> float:
        """q at reset."""
        return self.progress_quantity(self.initial_joint)

    def success_range(self) -> tuple[float, float]:
        """The interval of q that counts as success (one end infinite when `past_goal_succeeds`)."""
        low, high = self.goal - self.tolerance, self.goal + self.tolerance
        if not self.past_goal_succeeds:
            return low, high
        return (low, math.inf) if self.goal >= self.start else (-math.inf, high)

    def success(self, joint_position: float) -> bool:
        low, high = self.success_range()
        return low <= self.progress_quantity(joint_position) <= high

    def shortfall(self, quantity: float) -> float:
        """How far q is from the success range, in q's units; 0 inside it."""
        low, high = self.success_range()
        return max(low - quantity, quantity - high, 0.0)

    def format(self, quantity: float) -> str:
        """q in the task's unit, e.g. '0.040 m', '82.5 deg'."""
        if self.unit == "deg":
            return f"{round(math.degrees(quantity), 1) + 0.0:.1f} deg"  # + 0.0: no "-0.0"
        return f"{round(quantity, 3) + 0.0:.3f} {self.unit}"

    def describe(self, quantity: float, best: float | None = None) -> str:
        """Where q stands against the success condition, e.g. 'drawer opening 0.040 m; success needs >= 0.130 m
        (goal 0.160 m +- 0.030 m): 0.090 m short'; `best`: the q nearest success reached earlier, said when it
        was nearer than q is now by more than 1% of the travel from the start to the goal."""
        low, high = self.success_range()
        needs = (f"{self.format(low)} to {self.format(high)}" if math.isfinite(low) and math.isfinite(high) else
                 f">= {self.format(low)}" if math.isfinite(low) else f"<= {self.format(high)}")
        text = (f"{self.measure} {self.format(quantity)}; success needs {needs} (goal {self.format(self.goal)} "
                f"+- {self.format(self.tolerance)})")
        gap = self.shortfall(quantity)
        if gap == 0.0:
            text += ": met"
        else:
            beyond = (quantity - self.goal) * math.copysign(1.0, self.goal - self.start) > 0
            text += f": {self.format(gap)} {'past the goal' if beyond else 'short'}"
        if best is not None and self.shortfall(best) < gap - 0.01 * abs(self.goal - self.start):
            text += f" (nearest earlier: {self.format(best)})"
        return text

    def progress(self, joint_position: float) -> float:
        """Articulation progress in [0, 1] from the start towards the goal."""
        quantity = self.progress_quantity(joint_position)
        return float(np.clip((quantity - self.start) / (self.goal - self.start), 0.0, 1.0))


TASKS: dict[str, TaskSpec] = {}


def register_task(spec: TaskSpec) -> TaskSpec:
    """Add `spec` to the registry under its (new) name; returns it."""
    if spec.name in TASKS:
        raise ValueError(f"task '{spec.name}' is already registered")
    if spec.goal == spec.start:
        raise ValueError(f"task '{spec.name}': the goal {spec.goal} is where the articulation starts")
    TASKS[spec.name] = spec
    return spec


def task_names() -> tuple[str, ...]:
    """The registered tasks' names, in registration order."""
    return tuple(TASKS)


def task_spec(name: str) -> TaskSpec:
    """The task called `name`, or a ValueError that lists the known tasks."""
    if name not in TASKS:
        raise ValueError(f"unknown task '{name}' (known tasks: {', '.join(TASKS)})")
    return TASKS[name]


# Meta-World drawer-open-v3: handle within 3 cm of fully open.
register_task(TaskSpec(name="drawer-open", text="open the drawer", object=DRAWER, expert=drawer_open,
                       nominal_xy=(0.82, 0.0), xy_range=(0.05, 0.12), goal=DRAWER_TRAVEL, tolerance=0.03,
                       measure="drawer opening"))
# Meta-World drawer-close-v3: starts 0.15 m open; success when within ~3 cm of closed.
register_task(TaskSpec(name="drawer-close", text="close the drawer", object=DRAWER, expert=drawer_close,
                       nominal_xy=(0.74, 0.0), xy_range=(0.06, 0.12), initial_joint=-0.15, goal=0.0,
                       tolerance=0.03, measure="drawer opening"))
# Meta-World button-press-v3 (the paper's ButtonSide): button pressed to within 2 cm of its stop.
register_task(TaskSpec(name="button-side", text="press the button from the side", object=BUTTON_SIDE,
                       expert=button_side, nominal_xy=(0.78, 0.0), keypoint_site="button",
                       goal=BUTTON_TRAVEL, tolerance=0.02, camera_target_height=0.12, measure="button depth"))
# Meta-World button-press-topdown-v3: the same, pressing down.
register_task(TaskSpec(name="button-top", text="press the button from the top", object=BUTTON_TOP,
                       expert=button_top, nominal_xy=(0.56, 0.0), keypoint_site="button",
                       goal=BUTTON_TRAVEL, tolerance=0.02, camera_target_height=0.2, measure="button depth"))
# Meta-World lever-pull-v3: lever within pi/24 of vertical.
register_task(TaskSpec(name="lever-pull", text="pull the lever up", object=LEVER, expert=lever_pull,
                       nominal_xy=(0.78, 0.10), xy_range=(0.05, 0.12), goal=LEVER_TRAVEL, tolerance=np.pi / 24,
                       past_goal_succeeds=False, camera_target_height=0.25, measure="lever angle",
                       unit="deg"))
