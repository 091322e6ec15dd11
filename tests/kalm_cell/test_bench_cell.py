"""`kalm bench cell` smoke run: one task through the whole graph (record, /kalm/distill, train, trials).

drawer-open with 10 demos: the demo count `make demo` distills (fewer random views can leave too few candidates
verified, which is the perception benchmark's business, not this plumbing test's)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.graph


def test_one_task_runs_through_the_graph_and_writes_the_tables(tmp_path):
    out = tmp_path / "bench"
    process = subprocess.run([sys.executable, "-m", "kalm_cell.cli", "bench", "cell", "--tasks", "drawer-open",
                              "--demos", "10", "--trials", "2", "--steps", "40", "--out", str(out)],
                             cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert process.returncode == 0, (process.stdout + process.stderr)[-4000:]
    results = json.loads((out / "results.json").read_text())
    task = results["tasks"]["drawer-open"]
    assert task["trials"] == 2 and 0.0 <= task["success_rate"] <= 1.0
    assert results["mean_success_rate"] == task["success_rate"]
    run = json.loads((out / "drawer-open" / "run" / "results.json").read_text())
    assert [t["seed"] for t in run["trials"]] == [1000, 1001]  # every trial went through /kalm/run_skill
    assert f"| drawer-open | 2 | {100 * task['success_rate']:.0f} |" in (out / "table.md").read_text()
    assert (out / "success.png").stat().st_size > 0
    assert (out / "drawer-open" / "skills" / "drawer-open" / "policy" / "checkpoint.pt").is_file()
