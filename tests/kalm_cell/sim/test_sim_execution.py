"""Trajectories: the safety layer's rejection names limit and waypoint and nothing moves; accepted ones execute."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from kalm_cell.sim.cell import SimCell
from kalm_cell.sim.experts import ExpertFailure, plan_expert, run_expert
from kalm_cell.sim.limits import TrajectoryRejected
from kalm_cell.sim.tasks import TASKS


@pytest.fixture(scope="module")
def cell() -> SimCell:
    cell = SimCell("button-top")
    yield cell
    cell.close()


def _ramp(cell: SimCell, joint: int, delta: float, duration: float, points: int = 20):
    q0 = cell.arm_positions()
    s = 0.5 * (1 - np.cos(np.pi * np.arange(1, points + 1) / points))
    positions = np.repeat(q0[None], points, axis=0)
    positions[:, joint] += s * delta
    return list(cell.config.description.joint_names), positions, np.linspace(duration / points, duration, points)


def test_short_trajectory_executes_and_ends_at_its_last_waypoint(cell: SimCell) -> None:
    cell.reset(0)
    names, positions, times = _ramp(cell, joint=0, delta=0.3, duration=1.5)
    checked = cell.check(names, positions, times, np.full(len(times), 0.5))
    cell.run_trajectory(checked, settle=0.3)
    assert np.abs(cell.arm_positions() - positions[-1]).max() < 0.01
    assert cell.gripper_opening() == pytest.approx(0.5, abs=0.05)
    assert not cell.execution_status().active


def test_trajectory_outside_the_joint_limits_is_rejected_and_nothing_moves(cell: SimCell) -> None:
    cell.reset(0)
    names, positions, times = _ramp(cell, joint=3, delta=3.0, duration=10.0)  # joint 4 past its upper limit
    before = cell.arm_positions()
    with pytest.raises(TrajectoryRejected, match=r"joint position at waypoint \d+: fr3_joint4"):
        cell.check(names, positions, times)
    cell.step_for(0.5)
    assert np.abs(cell.arm_positions() - before).max() < 1e-4


@pytest.mark.parametrize(("change", "reason"), [
    ("fast", r"joint velocity at waypoint \d+: fr3_joint1"),
    ("names", "joint names"),
    ("start", "start state at waypoint 0"),
    ("gripper", "gripper at waypoint 3: opening 1.5"),
    ("times", "times must strictly increase"),
    ("single", r"trajectory: has 1 point\(s\): at least 2"),
    ("negative", "trajectory timing at waypoint 0: time_from_start -"),
])
def test_bad_trajectories_are_rejected_with_the_reason(cell: SimCell, change: str, reason: str) -> None:
    cell.reset(0)
    names, positions, times = _ramp(cell, joint=0, delta=0.5, duration=2.0)
    gripper = np.full(len(times), 1.0)
    if change == "fast":
        times = times / 20
    elif change == "names":
        names = [f"panda_joint{i}" for i in range(1, 8)]
    elif change == "start":
        positions = positions + 0.2
    elif change == "gripper":
        gripper[3] = 1.5
    elif change == "times":
        times = times.copy()
        times[5] = times[4]
    elif change == "single":  # one point at t = 0: the sim bridge would divide by the zero duration
        positions, times, gripper = positions[:1], np.zeros(1), gripper[:1]
    elif change == "negative":
        times = times - times[-1]
    with pytest.raises(TrajectoryRejected, match=reason):
        cell.check(names, positions, times, gripper)


@pytest.mark.parametrize("task", list(TASKS))
def test_expert_succeeds_on_a_few_seeds(task: str) -> None:
    cell = SimCell(task)
    for seed in (0, 1):
        cell.reset(seed)
        assert not cell.task_status().success
        assert run_expert(cell), f"{task} seed {seed}: {cell.task_status()}"
    cell.close()


def test_expert_plan_is_deterministic_for_a_seed(cell: SimCell) -> None:
    cell.reset(5)
    first = plan_expert(cell)
    cell.reset(5)
    second = plan_expert(cell)
    np.testing.assert_array_equal(first.positions, second.positions)
    np.testing.assert_array_equal(first.times, second.times)


def test_unreachable_scene_is_an_expert_failure_not_a_crash(cell: SimCell) -> None:
    cell.reset(0)
    cell.model.body_pos[cell._object_body] = [2.0, 0.0, 0.0]  # 2 m away: out of reach
    mujoco.mj_forward(cell.model, cell.data)
    with pytest.raises(ExpertFailure, match="button-top seed 0"):
        plan_expert(cell)
