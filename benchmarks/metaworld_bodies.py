"""A Meta-World task's object and its moving part, read from the MjModel (no per-task table).

The object is the subtree of a body under the world that is neither the robot (the subtree holding an actuated
joint), nor a mocap body, nor fixed scenery (no joint at all): an articulated root (one whose subtree holds a hinge
or slide joint) first, else a free-jointed one. Its moving part is every body that a hinge or slide joint in that
subtree moves (the joint's body and its subtree); the rest of the object is its support.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import mujoco
import numpy as np

MOVING_JOINTS = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))


@dataclass(frozen=True)
class TaskBodies:
    root: int                   # the object's root body
    object: frozenset[int]      # the root's subtree
    moving: frozenset[int]      # bodies a hinge or slide joint of the object moves (empty for a free object)

    def describe(self, model: mujoco.MjModel) -> str:
        moving = ", ".join(sorted(model.body(b).name or str(b) for b in self.moving)) or "none"
        return f"object {model.body(self.root).name} ({len(self.object)} bodies), moving part: {moving}"


def subtree(model: mujoco.MjModel, root: int) -> frozenset[int]:
    """`root` and every body below it."""
    return frozenset(b for b in range(model.nbody) if in_subtree(model, b, root))


def in_subtree(model: mujoco.MjModel, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = int(model.body_parentid[body])
    return root == 0


def _actuated_bodies(model: mujoco.MjModel) -> set[int]:
    joint = int(mujoco.mjtTrn.mjTRN_JOINT)
    return {int(model.jnt_bodyid[model.actuator_trnid[a, 0]]) for a in range(model.nu)
            if model.actuator_trntype[a] == joint}


def task_bodies(model: mujoco.MjModel) -> TaskBodies:
    """The task's object and moving part (module docstring); a ValueError naming the bodies seen when none fits."""
    actuated = _actuated_bodies(model)
    articulated, free = [], []
    for root in (b for b in range(1, model.nbody) if model.body_parentid[b] == 0 and model.body_mocapid[b] < 0):
        bodies = subtree(model, root)
        if bodies & actuated:
            continue  # the robot
        joints = [j for j in range(model.njnt) if int(model.jnt_bodyid[j]) in bodies]
        movers = [j for j in joints if int(model.jnt_type[j]) in MOVING_JOINTS]
        if movers:
            moving = frozenset().union(*(subtree(model, int(model.jnt_bodyid[j])) for j in movers))
            articulated.append(TaskBodies(root, bodies, moving))
        elif joints:
            free.append(TaskBodies(root, bodies, frozenset()))
    found = articulated or free
    if not found:
        names = ", ".join(model.body(b).name for b in range(1, model.nbody) if model.body_parentid[b] == 0)
        raise ValueError(f"no articulated or free object under the world (its bodies: {names})")
    # Several articulated roots (a channel that sets the goal beside the object): the one with the most bodies.
    return max(found, key=lambda t: len(t.object))


def object_root(model: mujoco.MjModel) -> str:
    """The name of the object's root body."""
    return model.body(task_bodies(model).root).name


def keypoint_shares(bodies: np.ndarray, task: TaskBodies) -> dict[str, float]:
    """The share of keypoints (their true body ids; -1 off everything) on the moving part and on the object."""
    bodies = np.asarray(bodies, dtype=int)
    if len(bodies) == 0:
        return {"on_moving": 0.0, "on_object": 0.0}
    return {"on_moving": float(np.isin(bodies, list(task.moving)).mean()),
            "on_object": float(np.isin(bodies, list(task.object)).mean())}


class ObjectRoots(Mapping[str, str]):
    """Meta-World env name -> the object's root body name, found from each env's model when first asked."""

    def __init__(self) -> None:
        self._roots: dict[str, str] = {}

    def __getitem__(self, env_name: str) -> str:
        if env_name not in self._roots:
            from metaworld.env_dict import ALL_V3_ENVIRONMENTS

            if env_name not in ALL_V3_ENVIRONMENTS:
                raise KeyError(f"'{env_name}' is no Meta-World v3 env")
            env = ALL_V3_ENVIRONMENTS[env_name]()
            try:
                self._roots[env_name] = object_root(env.unwrapped.model)
            finally:
                env.close()
        return self._roots[env_name]

    def __iter__(self) -> Iterator[str]:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        return iter(ALL_V3_ENVIRONMENTS)

    def __len__(self) -> int:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        return len(ALL_V3_ENVIRONMENTS)
