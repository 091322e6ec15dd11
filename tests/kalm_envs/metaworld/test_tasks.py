"""Meta-World's tasks are one registry of records, `kalm bench metaworld` offers exactly them, and the
environments import no policy (nor perception, planner or the cell)."""

from __future__ import annotations

from pathlib import Path

import pytest

from kalm_cell.cli import main as kalm
from kalm_envs.metaworld.tasks import TASKS, KeypointSpec, MetaWorldTask, task_spec
from tests.test_layering import imported_modules, module_name

ROOT = Path(__file__).resolve().parents[3]
ENVIRONMENT_MAY_IMPORT = ("kalm_envs", "kalm_msgs", "kalm_msgs_py", "kalm_runtime")


@pytest.mark.parametrize("name", list(TASKS))
def test_every_task_is_a_complete_record(name):
    task = TASKS[name]
    assert isinstance(task, MetaWorldTask) and task.name == name and task.env_name.endswith("-v3")
    assert task.keypoints and all(isinstance(k, KeypointSpec) for k in task.keypoints)
    assert callable(task.success) and callable(task.stock_object)
    assert task_spec(task.env_name) is task_spec(name) is task


def test_unknown_task_names_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown Meta-World task 'drawer-opne' \(known: drawer-open, "):
        task_spec("drawer-opne")


def test_bench_metaworld_offers_the_registrys_tasks(capsys):
    with pytest.raises(SystemExit):
        kalm(["bench", "metaworld", "--help"])
    assert f"({','.join(TASKS)})" in "".join(capsys.readouterr().out.split())  # help wraps lines at hyphens


def test_environments_import_no_policy():
    imports = [(path, line, target) for path in sorted((ROOT / "kalm_envs").rglob("*.py"))
               for line, target in imported_modules(path.read_text(), module_name(path))
               if target.startswith("kalm") and target.split(".")[0] not in ENVIRONMENT_MAY_IMPORT]
    assert not imports, imports
