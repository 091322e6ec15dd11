"""Property: whatever the planner returns as feasible, the bridges' SafetyGuard accepts.

Random problems from the benchmark's independent generator (benchmarks/planner_problems.py: random start and goal
configurations, a 48-pose execution from forward kinematics, a box between start and goal as a primitive or as
surface points, a floating box by the elbow, a box a few millimetres from the start's arm, an execution that holds
still for a few near-repeated poses), fixed seeds. Every
answer is encoded as the planner node sends it and decoded as the bridge receives it (kalm_msgs_py), then checked
by `kalm_cell.safety.SafetyGuard` with the bridges' default settings: the approach from the start, the execution
from the approach's end, with the execution's gripper values. The request budget is 0.5 s here (the node's is 1 s)
to keep the test short; it bounds only the problems the planner cannot solve.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from benchmarks.planner_problems import CLASSES, Candidate, Generator, Recheck, planner_settings
from kalm_planner.feasibility import FeasibilityChecker

PROBLEMS_PER_CLASS = 30  # 180 problems in all: about 45 s on 2 idle cores, 90 s on loaded ones
MIN_RETURNED = {"table": 0.9, "between": 0.8, "between_points": 0.7, "elbow": 0.8, "start_near": 0.7, "hold": 0.9}


@pytest.fixture(scope="module")
def generator(franka) -> Generator:
    return Generator(franka)


@pytest.fixture(scope="module")
def recheck(franka) -> Recheck:
    return Recheck(franka)


@pytest.mark.parametrize("kind", CLASSES)
def test_every_feasible_answer_is_accepted_by_the_bridges_guard(franka, generator, recheck, kind):
    returned, refusals = 0, []
    for index in range(PROBLEMS_PER_CLASS):
        problem = generator.problem(kind, np.random.default_rng([7, CLASSES.index(kind), index]))
        checker = FeasibilityChecker(franka, dataclasses.replace(planner_settings(problem), request_time_limit=0.5))
        result = checker.check([Candidate(problem.poses, problem.gripper)], problem.start, problem.scene_points())
        if not result.success:
            continue
        returned += 1
        refusal = recheck.bridge_refusal(problem, result.approach, result.execution)
        if refusal:
            refusals.append(f"problem {index}: {refusal}")
    assert refusals == []
    assert returned >= MIN_RETURNED[kind] * PROBLEMS_PER_CLASS, f"only {returned} of {PROBLEMS_PER_CLASS} returned"
