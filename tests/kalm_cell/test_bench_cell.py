"""`kalm bench cell` smoke run: one task through the whole graph (record, /kalm/distill, train, trials).

drawer-open with 10 demos: the demo count `make demo` distills (fewer random views can leave too few candidates
verified, which is the perception benchmark's business, not this plumbing test's)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.graph


def test_one_task_runs_through_the_graph_and_writes_the_tables(tmp_path, graph_domain):
    out = tmp_path / "bench"
    process = subprocess.run([sys.executable, "-m", "kalm_cell.cli", "bench", "cell", "--tasks", "drawer-open",
                              "--demos", "10", "--trials", "2", "--steps", "40", "--out", str(out)],
                             cwd=ROOT, capture_output=True, text=True, timeout=900,
                             env={**os.environ, "ROS_DOMAIN_ID": str(graph_domain)})
    printed = (process.stdout + process.stderr)[-4000:]
    assert process.returncode == 0, printed
    results = json.loads((out / "results.json").read_text())
    task = results["tasks"]["drawer-open"]
    assert task["trials"] == 2, f"{task.get('error')}\n{printed}"
    assert 0.0 <= task["success_rate"] <= 1.0
    assert results["mean_success_rate"] == task["success_rate"]
    run = json.loads((out / "drawer-open" / "run" / "results.json").read_text())
    assert [t["seed"] for t in run["trials"]] == [1000, 1001]  # every trial went through /kalm/run_skill
    assert f"| drawer-open | 2 | {100 * task['success_rate']:.0f} |" in (out / "table.md").read_text()
    assert (out / "success.png").stat().st_size > 0
    assert (out / "drawer-open" / "skills" / "drawer-open" / "policy" / "checkpoint.pt").is_file()


def test_a_task_whose_skill_fails_scores_zero_and_the_others_still_run(tmp_path, monkeypatch):
    import kalm_cell.bench_cell as bench
    from kalm_cell.cli import main
    from kalm_runtime.errors import CliError

    def prepare(task, demos, out, camera_distance, steps):
        if task == "drawer-close":
            raise CliError("distillation failed: 0/50 candidates verified")
        return out / "skills" / task, {"record": 1.0}

    def trials(skill_dir, task, skill, count, first_seed, dry_run, out, camera_distance):
        out.mkdir(parents=True)
        (out / "results.json").write_text(json.dumps({"success_rate": 0.5, "trials": [{"seed": s} for s in
                                                                                      range(count)]}))
        return out / "report.md"

    monkeypatch.setattr(bench, "prepare_skill", prepare)
    monkeypatch.setattr(bench, "run_trials", trials)
    assert main(["bench", "cell", "--tasks", "drawer-open,drawer-close,lever-pull", "--trials", "4",
                 "--out", str(tmp_path)]) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    assert {t: r["success_rate"] for t, r in results["tasks"].items()} == \
        {"drawer-open": 0.5, "drawer-close": 0.0, "lever-pull": 0.5}
    assert results["mean_success_rate"] == pytest.approx(1 / 3)
    table = (tmp_path / "table.md").read_text()
    assert "| drawer-close | 0 | 0 |" in table and "distillation failed" in table and "**33**" in table


def test_reuse_runs_trials_with_the_earlier_skills_and_trains_nothing(tmp_path, monkeypatch):
    import kalm_cell.bench_cell as bench
    from kalm_cell.cli import main

    earlier = tmp_path / "earlier"
    checkpoint = earlier / "drawer-open" / "skills" / "drawer-open" / "policy" / "checkpoint.pt"
    checkpoint.parent.mkdir(parents=True)
    checkpoint.write_bytes(b"weights")
    used = []

    def prepare(*_args):
        raise AssertionError("--reuse must not record, distill or train")

    def trials(skill_dir, task, skill, count, first_seed, dry_run, out, camera_distance):
        used.append(skill_dir)
        out.mkdir(parents=True)
        (out / "results.json").write_text(json.dumps({"success_rate": 1.0, "trials": [{"seed": 0}] * count}))
        return out / "report.md"

    monkeypatch.setattr(bench, "prepare_skill", prepare)
    monkeypatch.setattr(bench, "run_trials", trials)
    assert main(["bench", "cell", "--tasks", "drawer-open,lever-pull", "--trials", "3", "--reuse", str(earlier),
                 "--out", str(tmp_path / "again")]) == 0
    assert used == [checkpoint.parents[1].resolve()]
    results = json.loads((tmp_path / "again" / "results.json").read_text())
    assert results["tasks"]["drawer-open"]["success_rate"] == 1.0
    assert "no trained skill" in results["tasks"]["lever-pull"]["error"]


def test_perturb_runs_open_and_closed_loop_on_the_same_seeds_with_and_without_the_nudge(tmp_path, monkeypatch):
    import kalm_cell.bench_cell as bench
    from kalm_cell.cli import main

    arms = []
    outcome = {  # (closed loop, nudged) -> successes per trial and re-plans in each trial
        (False, False): ([True, True, True], [0, 0, 0]), (True, False): ([True, True, True], [0, 0, 0]),
        (False, True): ([False, True, False], [0, 0, 0]), (True, True): ([True, True, False], [1, 2, 1])}

    def trials(skill_dir, task, skill, count, first_seed, dry_run, out, camera_distance, perturb=None,
               closed_loop=False):
        arms.append((out.name, first_seed, count, perturb, closed_loop))
        successes, replans = outcome[(closed_loop, perturb is not None)]
        out.mkdir(parents=True)
        (out / "results.json").write_text(json.dumps({"trials": [
            {"seed": first_seed + k, "success": ok, "replans": ["moved"] * n,
             "watched": [{"stage": "approach", "detections": 3, "usable": 3, "checks": 16, "seconds": 2.0}]
             if closed_loop else []}
            for k, (ok, n) in enumerate(zip(successes, replans, strict=True))]}))
        return out / "report.md"

    monkeypatch.setattr(bench, "prepare_skill", lambda task, *_: (tmp_path / "skills" / task, {}))
    monkeypatch.setattr(bench, "run_trials", trials)
    assert main(["bench", "cell", "--tasks", "lever-pull", "--trials", "3", "--first-seed", "2000",
                 "--perturb", "approach", "--perturb-delay", "0.7", "--out", str(tmp_path / "out")]) == 0
    assert [(name, seed, count, closed) for name, seed, count, _, closed in arms] == [
        ("run-open", 2000, 3, False), ("run-closed", 2000, 3, True), ("run-open-perturbed", 2000, 3, False),
        ("run-closed-perturbed", 2000, 3, True)]
    nudges = [perturb for *_, perturb, _ in arms]
    assert nudges[:2] == [None, None]
    assert all(p.stage == "approach" and p.delay == 0.7 for p in nudges[2:])
    results = json.loads((tmp_path / "out" / "results.json").read_text())
    task = results["tasks"]["lever-pull"]
    assert task["success_rate"] == pytest.approx(2 / 3)  # the closed loop's, under perturbation
    assert task["arms"]["open perturbed"]["success_rate"] == pytest.approx(1 / 3)
    assert task["arms"]["closed perturbed"]["replans"] == 4
    assert task["arms"]["closed perturbed"]["replanned_trials"] == 3
    assert results["perturbation"] == {"stage": "approach", "delay_s": 0.7}
    assert task["arms"]["closed"]["redetections_per_s"] == 1.5 and task["arms"]["open"]["redetections_per_s"] is None
    assert task["arms"]["closed"]["checks_per_s"] == 8.0
    table = (tmp_path / "out" / "table.md").read_text()
    assert "| lever-pull | 3 | 100 | 100 | 33 | 67 | 0 / 4 | 1.5-1.5 / 8.0-8.0 |" in table
    assert (tmp_path / "out" / "success.png").stat().st_size > 0


def test_arms_picks_which_arms_run_and_names_unknown_ones(tmp_path, monkeypatch, capsys):
    import kalm_cell.bench_cell as bench
    from kalm_cell.cli import main

    ran = []

    def trials(skill_dir, task, skill, count, first_seed, dry_run, out, camera_distance, perturb=None,
               closed_loop=False):
        ran.append(out.name)
        out.mkdir(parents=True)
        (out / "results.json").write_text(json.dumps({"trials": [{"seed": 0, "success": closed_loop}]}))
        return out / "report.md"

    monkeypatch.setattr(bench, "prepare_skill", lambda task, *_: (tmp_path / "skills" / task, {}))
    monkeypatch.setattr(bench, "run_trials", trials)
    assert main(["bench", "cell", "--tasks", "button-top", "--trials", "1", "--perturb", "execute",
                 "--arms", "closed-perturbed,open-perturbed", "--out", str(tmp_path / "out")]) == 0
    assert ran == ["run-open-perturbed", "run-closed-perturbed"]  # in the benchmark's order
    assert json.loads((tmp_path / "out" / "results.json").read_text())["tasks"]["button-top"]["success_rate"] == 1.0
    assert "| button-top | 1 | - | - | 0 | 100 | - / 0 | - / - |" in (tmp_path / "out" / "table.md").read_text()
    assert "| **mean** | | - | - | **0** | **100** |" in (tmp_path / "out" / "table.md").read_text()  # arms not run: -
    assert main(["bench", "cell", "--tasks", "button-top", "--perturb", "execute", "--arms", "closed,sideways",
                 "--out", str(tmp_path / "bad")]) != 0
    assert "--arms: unknown arm(s) ['sideways']" in capsys.readouterr().err
