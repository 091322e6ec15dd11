"""Closed loop: the executive watches the object until the tool touches it (`watch_object:=true`: the approach,
the execution before contact) and re-plans when it moved. The graph: the MuJoCo sim bridge (drawer-open), a
stand-in perception whose keypoints move with the sim object (`follow_object:=true`), the stand-in policy (straight
descents onto the keypoints), the real planner and executive, every node its own process; trials through
`CellClient` with `kalm run --perturb`'s nudge."""

from __future__ import annotations

import pytest
from std_srvs.srv import SetBool

from kalm_cell.cell_client import Perturb
from tests.graph.sim_standin_cell import sim_standin_cell
from tests.ros_harness import wait_for

pytestmark = pytest.mark.graph
SEED = 3


@pytest.fixture(scope="module")
def cell(graph_domain):
    with sim_standin_cell(graph_domain, "replan_cli", SEED, perception=("-p", "follow_object:=true"),
                          executive=("-p", "watch_object:=true", "-p", "watch_period:=0.2"),
                          # slow motions: at the default speeds the descent reaches contact 0.5 s into the
                          # execution, too soon for a nudge 0.1 s in and a re-detection on a loaded machine
                          planner=("-p", "max_tool_speed:=0.1")) as running:
        yield running


def trial(client, seed: int, stage: str = "approach") -> tuple[object, list]:
    feedback = []
    client.reset("drawer-open", seed)
    record = client.run_trial("test-skill", seed, timeout=180.0, perturb=Perturb(stage, 0.1),
                              on_feedback=lambda f: feedback.append((f.stage, f.detail)))
    return record, feedback


def occlude(client, on: bool) -> None:
    service = client.node.create_client(SetBool, "/standin_perception/occluded")
    assert service.wait_for_service(timeout_sec=30)
    try:
        future = service.call_async(SetBool.Request(data=on))
        assert wait_for(future.done, 30) and future.result().success
    finally:
        client.node.destroy_client(service)


def test_a_nudge_during_the_approach_triggers_exactly_one_replan(cell):
    client, _ = cell
    record, feedback = trial(client, SEED)
    assert record.perturbation and "error" not in record.perturbation, record.perturbation
    replans = [detail for stage, detail in feedback if stage == "replan"]
    print(f"\nnudge {record.perturbation}; re-plans: {replans}; {record.reason}; feedback {feedback}")
    assert len(replans) == 1 and "the object moved" in replans[0], feedback
    started = [stage for stage, detail in feedback if detail == "started"]
    assert started == ["detect", "sample", "feasibility", "approach", "detect", "sample", "feasibility", "approach",
                       "execute"], started
    # the stand-in skill runs to its end (the drawer stays shut: the trial's verdict is the task's own measure)
    assert record.executive_success, record.reason


def test_a_nudge_in_the_execution_before_contact_triggers_exactly_one_replan(cell):
    client, _ = cell
    record, feedback = trial(client, SEED, "execute")  # the descents start 0.15 m above
    assert record.perturbation and "error" not in record.perturbation, record.perturbation
    replans = [detail for stage, detail in feedback if stage == "replan"]
    print(f"\nnudge {record.perturbation}; re-plans: {replans}; {record.reason}; feedback {feedback}")
    assert len(replans) == 1 and replans[0].endswith("during the execution, before contact"), feedback
    started = [stage for stage, detail in feedback if detail == "started"]
    assert started[:8] == ["detect", "sample", "feasibility", "approach", "execute", "detect", "sample",
                           "feasibility"], started
    assert started[-1] == "execute" and record.executive_success, record.reason


def test_thin_answers_while_the_arm_is_in_the_way_trigger_none(cell):
    client, _ = cell
    occlude(client, True)
    try:
        record, feedback = trial(client, SEED)
    finally:
        occlude(client, False)
    assert record.perturbation and "error" not in record.perturbation, record.perturbation
    assert not [detail for stage, detail in feedback if stage == "replan"], feedback
    assert record.executive_success, record.reason
    started = [stage for stage, detail in feedback if detail == "started"]
    assert started == ["detect", "sample", "feasibility", "approach", "execute"], started
