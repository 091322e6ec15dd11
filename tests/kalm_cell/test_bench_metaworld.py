"""`kalm bench metaworld` smoke run (all tasks, 5 episodes, seed 0) and its one-line errors."""

from __future__ import annotations

import json

import pytest

from kalm_cell.cli import main as kalm
from kalm_envs.metaworld.tasks import TASKS
from tests.kalm_policy.conftest import _one_torch_thread  # noqa: F401  (autouse: one torch thread)

pytestmark = pytest.mark.slow


def test_bench_smoke_run_writes_results_table_and_chart(tmp_path, capsys):
    out = tmp_path / "bench"
    code = kalm(["bench", "metaworld", "--tasks", "all", "--demos", "10", "--episodes", "5", "--seeds", "0",
                 "--train-steps", "30", "--image-size", "160x120", "--out", str(out), "--quiet"])
    assert code == 0
    results = json.loads((out / "results.json").read_text())
    runs = results["runs"]
    assert {(r["task"], r["policy"]) for r in runs} == {(t, p) for t in TASKS for p in ("diffuser", "replay")}
    for run in runs:
        assert run["demos"] == 10 and run["seed"] == 0 and len(run["episodes"]) == 5
        assert run["success_rate"] == 100.0 * sum(e["success"] for e in run["episodes"]) / 5
        assert len({e["scene_seed"] for e in run["episodes"]}) == 5
    # every policy meets the same test scenes
    scenes = {(r["task"], r["policy"]): [e["scene_seed"] for e in r["episodes"]] for r in runs}
    assert all(scenes[(t, "diffuser")] == scenes[(t, "replay")] for t in TASKS)
    # the no-learning floor works through the whole pipeline (deterministic: fixed seeds)
    replay = [r["success_rate"] for r in runs if r["policy"] == "replay"]
    assert sum(replay) / len(replay) >= 80.0, replay
    table = (out / "table.md").read_text()
    assert "| paper KALM | diffuser (local) | replay (local) |" in table and "| **mean** | 81.60 |" in table
    assert all(f"`{spec.env_name}`" in table for spec in TASKS.values())
    assert (out / "success.png").stat().st_size > 5000
    assert (out / "checkpoints" / "drawer-open_seed0_demos10.pt").is_file()
    assert "wrote" in capsys.readouterr().out


@pytest.mark.parametrize(("arguments", "message"), [
    (["--tasks", "drawer-opne"], "unknown Meta-World task 'drawer-opne'"),
    (["--policy", "diffuser,magic"], "--policy must list diffuser and/or replay"),
    (["--image-size", "big"], "--image-size must look like 320x240"),
])
def test_bench_bad_arguments_are_one_line(tmp_path, capsys, arguments, message):
    assert kalm(["bench", "metaworld", "--out", str(tmp_path), *arguments]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
