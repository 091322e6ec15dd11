"""A cell task is one record: a task registered at run time is in every CLI's choices, SimCell resets it and
reports its own success and progress, and its expert runs, with no other file edited."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import replace

import pytest

from kalm_cell.cli import build_parser, main
from kalm_cell.sim.cell import SimCell
from kalm_cell.sim.expert_scripts import drawer_open
from kalm_cell.sim.experts import run_expert
from kalm_cell.sim.tasks import DRAWER, TASKS, TaskSpec, register_task, task_names

NAME = "drawer-open-halfway"


@pytest.fixture
def halfway() -> Iterator[TaskSpec]:
    """drawer-open's object and expert, nearer the robot and done once the drawer is 7 cm open."""
    spec = register_task(TaskSpec(name=NAME, text="open the drawer halfway", object=DRAWER, expert=drawer_open,
                                  nominal_xy=(0.80, 0.0), xy_range=(0.02, 0.06), goal=0.08, tolerance=0.01))
    yield spec
    TASKS.pop(NAME)


def test_the_new_task_is_a_choice_of_every_task_option(halfway: TaskSpec, tmp_path, monkeypatch) -> None:
    assert task_names()[-1] == NAME
    for command in (["run", "skill"], ["demo"], ["record", "--out", "x"]):
        assert build_parser(command[0]).parse_args([*command, "--task", NAME]).task == NAME
    with pytest.raises(SystemExit):
        build_parser("run").parse_args(["run", "skill", "--task", "drawer-open-fully"])

    import kalm_cell.bench_cell as bench

    ran = []

    def trials(skill_dir, task, skill, count, first_seed, dry_run, out, camera_distance):
        ran.append(task)
        out.mkdir(parents=True)
        (out / "results.json").write_text(json.dumps({"success_rate": 1.0, "trials": [{"seed": 0}] * count}))
        return out / "report.md"

    monkeypatch.setattr(bench, "prepare_skill", lambda task, demos, out, *_: (out / "skills" / task, {}))
    monkeypatch.setattr(bench, "run_trials", trials)
    assert main(["bench", "cell", "--tasks", NAME, "--trials", "1", "--out", str(tmp_path)]) == 0
    assert ran == [NAME] and NAME in bench.parse_tasks("all")


def test_a_skill_directory_named_after_the_new_task_is_that_task(halfway: TaskSpec) -> None:
    from kalm_cell.run_cli import task_in_name

    assert task_in_name(f"{NAME}_seed3") == NAME
    assert task_in_name("drawer-open_skill") == "drawer-open"


def test_the_registry_refuses_a_second_task_of_the_same_name_or_a_goal_at_the_start(halfway: TaskSpec) -> None:
    with pytest.raises(ValueError, match="already registered"):
        register_task(halfway)
    with pytest.raises(ValueError, match="where the articulation starts"):
        register_task(replace(halfway, name="drawer-stays", goal=0.0))
    assert "drawer-stays" not in TASKS


def test_simcell_resets_the_new_task_and_its_expert_meets_its_own_goal(halfway: TaskSpec) -> None:
    assert halfway.success(-0.075) and not TASKS["drawer-open"].success(-0.075)
    cell = SimCell(NAME)
    sample = cell.reset(0)
    assert sample.task == NAME and abs(sample.object_xy[0] - 0.80) <= 0.02
    status = cell.task_status()
    assert not status.success and status.progress == 0.0
    assert run_expert(cell), cell.task_status()
    status = cell.task_status()
    assert status.success and status.progress == 1.0 and status.quantity > halfway.goal
    cell.reset(0, task="drawer-open")  # back to a built-in task on the same model
    assert cell.task.name == "drawer-open" and not cell.task_status().success
    cell.close()
