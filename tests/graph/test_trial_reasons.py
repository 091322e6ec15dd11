"""A real trial that runs to its end but misses the task's success condition says which condition and by how much.

The graph: the MuJoCo sim bridge (drawer-open), the stand-in perception and policy (four keypoints around
(0.5, 0, 0.2) and straight descents onto them: well clear of the drawer), the real planner and executive, every
node its own process. The trial goes through the `CellClient` path `kalm run` uses: reset, /kalm/run_skill, the
simulator's task state. The executive reports success (the skill ran to its end); the drawer never moved, so the
trial fails and its reason is the drawer-open task's own measure against its goal."""

from __future__ import annotations

import re
import time

import numpy as np
import pytest

from tests.graph.sim_standin_cell import sim_standin_cell
from tests.ros_harness import wait_for

pytestmark = pytest.mark.graph
SEED = 3


@pytest.fixture(scope="module")
def cell(graph_domain):
    with sim_standin_cell(graph_domain, "trial_reason_cli", SEED) as running:
        yield running


def test_an_executed_trial_that_misses_the_goal_says_by_how_much(cell):
    client, processes = cell
    client.reset("drawer-open", SEED)
    record = client.run_trial("test-skill", SEED, timeout=180.0)
    print(f"\ntrial reason: {record.reason}")  # pytest -s
    assert record.executive_success, f"the stand-in skill should run to its end: {record.reason}"
    assert not record.success, record
    assert record.reason.startswith("task not achieved: drawer opening "), record.reason
    found = re.search(r"drawer opening (-?[\d.]+) m; success needs >= 0\.130 m \(goal 0\.160 m \+- 0\.030 m\): "
                      r"([\d.]+) m short; the tool came within ([\d.]+) m of the handle", record.reason)
    assert found, record.reason
    opening, short, approach = (float(v) for v in found.groups())
    assert abs(opening) < 0.01 and short == pytest.approx(0.130 - opening, abs=0.0015)
    assert approach > 0.1  # the descents end at x = 0.5 m, the drawer's handle is beyond 0.6 m
    assert record.stage_times[3] > 0  # it moved: the motion stage ran


def test_a_dry_run_is_judged_by_the_executive_and_says_what_it_planned(cell):
    client, _ = cell
    client.reset("drawer-open", SEED)
    record = client.run_trial("test-skill", SEED, dry_run=True, timeout=120.0)
    assert record.success and record.reason.startswith("dry run: candidate "), record


def test_a_trial_with_a_nudge_moves_the_object_during_the_approach_and_records_it(cell):
    """`kalm run --perturb approach`: the object is nudged once, during the approach, by the trial seed's random
    perturbation; the record (and so the report) says by how much and when."""
    from geometry_msgs.msg import PoseStamped

    from kalm_cell.cell_client import Perturb
    from kalm_cell.sim.randomization import random_perturbation
    from kalm_msgs_py.poses import pose_to_matrix

    client, _ = cell
    poses = []
    client.node.create_subscription(PoseStamped, "/kalm/sim/object_pose", poses.append, 10)
    client.reset("drawer-open", SEED)
    assert wait_for(lambda: poses, 30)
    before = pose_to_matrix(poses[-1].pose)
    stages = []
    record = client.run_trial("test-skill", SEED, timeout=180.0, perturb=Perturb("approach", 0.2),
                              on_feedback=lambda f: stages.append((f.stage, f.detail, time.monotonic())))
    nudge = record.perturbation
    expected = random_perturbation(SEED)
    assert nudge["stage"] == "approach" and "error" not in nudge, nudge
    assert (nudge["dx"], nudge["dy"]) == pytest.approx((expected.dx, expected.dy), abs=1e-4)
    assert nudge["dyaw_deg"] == pytest.approx(np.degrees(expected.dyaw), abs=0.01)
    started = record.stage_times[0] + record.stage_times[1] + record.stage_times[2]  # the approach's start
    assert nudge["after_s"] >= started + 0.2, (nudge, record.stage_times)
    after = pose_to_matrix(poses[-1].pose)
    assert np.allclose(after[:2, 3], before[:2, 3] + [expected.dx, expected.dy], atol=1e-3)
    assert [s for s, d, _ in stages if d == "started"].count("approach") == 1
