"""Every registered task says where its measure stands against its own success condition and by how much it
misses it (the reason a failed trial gives), and SimCell reports that, with the nearest the task came and the
tool's closest approach to the keypoint site, since the reset."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from kalm_cell.sim.cell import SimCell
from kalm_cell.sim.tasks import TASKS, TaskSpec

AMOUNT = re.compile(r": (-?[\d.]+) (m|deg) (short|past the goal)")


def _in_unit(spec: TaskSpec, quantity: float) -> float:
    return math.degrees(quantity) if spec.unit == "deg" else quantity


def _expected_shortfall(spec: TaskSpec, q: float) -> float:
    """The distance to the success condition, written out from the TaskSpec's definition."""
    if not spec.past_goal_succeeds:
        return max(0.0, abs(q - spec.goal) - spec.tolerance)
    if spec.goal >= spec.start:
        return max(0.0, spec.goal - spec.tolerance - q)
    return max(0.0, q - spec.goal - spec.tolerance)


@pytest.mark.parametrize("task", list(TASKS))
def test_each_task_describes_its_measure_against_its_success_condition_and_the_gap(task: str) -> None:
    spec = TASKS[task]
    assert spec.measure != "articulation", f"{task}: give the task a measure people read"
    travel = spec.goal - spec.start
    for fraction in np.linspace(-0.1, 1.3, 29):
        q = spec.start + fraction * travel
        text = spec.describe(q)
        assert text.startswith(f"{spec.measure} {spec.format(q)}; success needs "), text
        assert f"(goal {spec.format(spec.goal)} +- {spec.format(spec.tolerance)})" in text
        met = spec.success(-q)  # the tasks' joint positions are -q (progress_quantity)
        assert text.endswith(": met") == met, text
        if not met:
            amount = AMOUNT.search(text)
            assert amount, text
            gap = _expected_shortfall(spec, q)
            assert float(amount.group(1)) == pytest.approx(_in_unit(spec, gap), abs=0.002 if spec.unit == "m" else 0.1)
            beyond_goal = (q - spec.goal) * np.sign(travel) > 0
            assert amount.group(3) == ("past the goal" if beyond_goal else "short"), text


def test_a_nearer_earlier_value_is_named_and_a_drawer_that_did_not_move_says_the_whole_gap() -> None:
    spec = TASKS["drawer-open"]
    assert spec.describe(0.0) == ("drawer opening 0.000 m; success needs >= 0.130 m (goal 0.160 m +- 0.030 m): "
                                  "0.130 m short")
    assert spec.describe(0.02, best=0.09).endswith("0.110 m short (nearest earlier: 0.090 m)")
    assert "nearest" not in spec.describe(0.02, best=0.0201)  # no news within 1% of the travel
    lever = TASKS["lever-pull"]
    assert lever.describe(math.radians(100.0)).endswith(
        "success needs 82.5 deg to 97.5 deg (goal 90.0 deg +- 7.5 deg): 2.5 deg past the goal")
    close = TASKS["drawer-close"]
    assert close.describe(0.1).endswith("success needs <= 0.030 m (goal 0.000 m +- 0.030 m): 0.070 m short")


def test_simcell_reports_the_gap_the_nearest_value_and_the_tools_approach_since_the_reset() -> None:
    cell = SimCell("drawer-open")
    try:
        cell.reset(0)
        status = cell.task_status()
        assert status.summary.startswith("drawer opening 0.000 m; success needs >= 0.130 m") and \
            "0.130 m short" in status.summary
        tool_to_handle = float(np.linalg.norm(cell.tool_pose()[:3, 3] - cell.site_position("handle")))
        assert status.approach == pytest.approx(tool_to_handle, abs=1e-3)
        assert f"the tool came within {tool_to_handle:.3f} m of the handle" in status.summary
        joint = cell.model.jnt_qposadr[cell.model.joint(cell.task.object.joint).id]
        cell.data.qpos[joint] = -0.07  # the drawer pulled 7 cm open ...
        cell.step(1)
        cell.data.qpos[joint] = -0.01  # ... and pushed back to 1 cm
        cell.step(1)
        status = cell.task_status()
        assert status.nearest == pytest.approx(0.07, abs=0.002) and status.quantity == pytest.approx(0.01, abs=0.002)
        assert "0.120 m short (nearest earlier: 0.070 m)" in status.summary, status.summary
        cell.reset(1)  # a reset forgets both
        status = cell.task_status()
        assert status.nearest == pytest.approx(0.0, abs=0.002) and "nearest" not in status.summary
    finally:
        cell.close()
