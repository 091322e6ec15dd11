"""Scripted experts: each cell task's tool waypoints in the object frame O, for the cell's current scene.

An expert is a function `(SimCell) -> list[Waypoint]` that a task's `TaskSpec.expert` refers to
(kalm_cell/sim/tasks.py); `kalm_cell.sim.experts.plan_expert` maps the waypoints to the world and solves them with
the planner's IK. This module imports neither the planner nor MuJoCo, so the task registry (and the CLI's task
choices) stays light.

Tool frame conventions (kalm_tool: z = approach, y = finger closing axis):
- TOP_DOWN: approach -z_O, fingers close along y_O;
- FORWARD: approach into the object's front (+y_O) pitched 45 deg down, fingers close along x_O.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from kalm_cell.sim.cell import SimCell

TOP_DOWN = np.diag([-1.0, 1.0, -1.0])
# Top-down with the fingers closing along x_O: the hand's 20 cm width then runs parallel to the object's front.
TOP_DOWN_ACROSS = np.column_stack([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
FORWARD_TILT = np.radians(45.0)
OPEN, HALF_OPEN, CLOSED = 1.0, 0.6, 0.0
APPROACH_SPEED = 0.25  # m/s in free space
CONTACT_SPEED = 0.06  # m/s while touching the object
GRIPPER_TIME = 0.6  # s to close or open the fingers


def forward(tilt: float = FORWARD_TILT) -> np.ndarray:
    """Approach into the object's front (+y_O), pitched down by `tilt`; fingers close along x_O.

    A level approach (tilt 0) near the table needs the Franka's wrist past its joint-6 range, so the IK finds only
    contorted arms; 45 degrees keeps the arm in its usual elbow-up posture.
    """
    approach = np.array([0.0, np.cos(tilt), -np.sin(tilt)])
    closing = np.array([1.0, 0.0, 0.0])
    return np.column_stack([np.cross(closing, approach), closing, approach])


FORWARD = forward()
# The approach pitched 50 deg and turned a quarter turn about itself: the fingers pinch a bar that lies along x_O
# (drawer handle). A top-down pinch puts the 20 cm wide hand on the drawer case; at 60 deg its corner still
# touches the case, and below 40 deg the opened drawer folds the elbow past joint 4's limit.
FORWARD_PINCH = forward(np.radians(50.0)) @ np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Waypoint:
    position: np.ndarray  # tool position in O (m)
    rotation: np.ndarray  # tool orientation in O (3x3)
    gripper: float  # opening on arrival, [0 closed, 1 open]
    speed: float = APPROACH_SPEED  # tool speed on the way here (m/s)
    min_duration: float = 0.0  # s; a gripper-only step uses GRIPPER_TIME


def _at(position: np.ndarray, rotation: np.ndarray, gripper: float, speed: float = APPROACH_SPEED,
        min_duration: float = 0.0) -> Waypoint:
    return Waypoint(np.asarray(position, dtype=float), rotation, gripper, speed, min_duration)


def _grip(previous: Waypoint, gripper: float) -> Waypoint:
    return Waypoint(previous.position, previous.rotation, gripper, previous.speed, GRIPPER_TIME)


def in_object(cell: SimCell, site: str) -> np.ndarray:
    """A site's position in the object frame O."""
    world_to_object = np.linalg.inv(cell.object_pose())
    return (world_to_object @ np.append(cell.site_position(site), 1.0))[:3]


def drawer_open(cell: SimCell) -> list[Waypoint]:
    handle = in_object(cell, "handle")
    approach_axis = FORWARD_PINCH[:, 2]
    above = _at(handle - 0.10 * approach_axis, FORWARD_PINCH, HALF_OPEN)
    at_handle = _at(handle, FORWARD_PINCH, HALF_OPEN, CONTACT_SPEED)
    grasped = _grip(at_handle, CLOSED)
    pulled = _at(handle + [0, -0.15, 0], FORWARD_PINCH, CLOSED, CONTACT_SPEED)
    released = _grip(pulled, HALF_OPEN)
    return [above, at_handle, grasped, pulled, released,
            _at(pulled.position - 0.10 * approach_axis, FORWARD_PINCH, HALF_OPEN)]


def drawer_close(cell: SimCell) -> list[Waypoint]:
    handle = in_object(cell, "handle")
    front = handle + [0, -0.05, 0]  # closed fingertips (8.75 mm ahead of the tool) clear of the 9 mm handle bar
    pushed = handle + [0, 0.132, 0]  # the drawer is 0.15 m open; contact starts 17.75 mm ahead of the tool
    return [_at(front + [0, 0, 0.10], TOP_DOWN_ACROSS, CLOSED), _at(front, TOP_DOWN_ACROSS, CLOSED, CONTACT_SPEED),
            _at(pushed, TOP_DOWN_ACROSS, CLOSED, CONTACT_SPEED), _at(pushed + [0, 0, 0.10], TOP_DOWN_ACROSS, CLOSED)]


def button_side(cell: SimCell) -> list[Waypoint]:
    button = in_object(cell, "button")  # centre of the button's face; pressing moves it along +y_O
    return [_at(button + [0, -0.07, 0], FORWARD, CLOSED), _at(button + [0, -0.02, 0], FORWARD, CLOSED, 0.1),
            _at(button + [0, 0.042, 0], FORWARD, CLOSED, CONTACT_SPEED),
            _at(button + [0, -0.07, 0], FORWARD, CLOSED, 0.15)]


def button_top(cell: SimCell) -> list[Waypoint]:
    button = in_object(cell, "button")  # the face points up; pressing moves it along -z_O
    return [_at(button + [0, 0, 0.10], TOP_DOWN, CLOSED), _at(button + [0, 0, 0.02], TOP_DOWN, CLOSED, 0.1),
            _at(button + [0, 0, -0.046], TOP_DOWN, CLOSED, CONTACT_SPEED),
            _at(button + [0, 0, 0.10], TOP_DOWN, CLOSED, 0.15)]


def lever_pull(cell: SimCell) -> list[Waypoint]:
    from scipy.spatial.transform import Rotation  # here: scipy would double the CLI's start-up (task choices)

    handle, hinge = in_object(cell, "handle"), in_object(cell, "hinge")
    approach = _at(handle + [0, -0.08, 0], FORWARD, OPEN)
    at_handle = _at(handle, FORWARD, OPEN, CONTACT_SPEED)
    grasped = _grip(at_handle, CLOSED)
    # The ball turns freely in the pinch about the hinge axis (x_O), so the tool keeps its orientation.
    arc = [_at(hinge + Rotation.from_rotvec([-angle, 0, 0]).apply(handle - hinge), FORWARD, CLOSED, 0.08)
           for angle in np.linspace(0, np.pi / 2 - 0.03, 13)[1:]]
    released = _grip(arc[-1], OPEN)
    return [approach, at_handle, grasped, *arc, released, _at(arc[-1].position + [0, -0.10, 0], FORWARD, OPEN)]
