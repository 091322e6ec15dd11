"""`kalm run`'s hints name the right path (issue 30: the README sent users to a `skills/` folder `make demo` never
writes; --no-launch without a cell pointed to a graph.log that only a launched graph has)."""

from __future__ import annotations

from pathlib import Path

import pytest

from kalm_cell.run_cli import _wait_graph, skill_identity
from kalm_runtime.errors import CliError


def test_kalm_run_points_to_the_skill_make_demo_wrote(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(CliError, match=r"^skills/drawer-open: no such skill directory: distil one with `kalm "
                                       r"distill --task TEXT --demos BAGS --out skills/drawer-open`, then "
                                       r"`kalm train skills/drawer-open`$"):
        skill_identity(Path("skills/drawer-open"), None)
    for stamp in ("20260101-000000", "20260102-000000"):  # two `make demo` runs: the newer one is meant
        made = tmp_path / "runs" / f"{stamp}-demo" / "skills" / "drawer-open"
        made.mkdir(parents=True)
        (made / "skill.json").write_text("{}")
    with pytest.raises(CliError, match=r"no such skill directory: did you mean runs/20260102-000000-demo/skills/"
                                       r"drawer-open \(the skill `make demo` trained\)\?"):
        skill_identity(Path("skills/drawer-open"), None)
    (tmp_path / "skills" / "drawer-open").mkdir(parents=True)
    with pytest.raises(CliError, match=r"\(no skill.json\): run `kalm distill` first, with `--out skills/drawer-open`"):
        skill_identity(Path("skills/drawer-open"), None)


def test_no_launch_without_a_cell_says_how_to_start_one():
    class Silent:  # no cell graph: every wait runs out
        def wait_for_graph(self, timeout=120.0, simulator=True):
            raise CliError("action /kalm/run_skill is not available")

    start = "`kalm launch kalm_bringup sim_cell.launch.yaml skill_dir:=skills/drawer-open`"
    with pytest.raises(CliError) as err:
        _wait_graph(Silent(), None, start, timeout=0.3)
    assert str(err.value) == f"no cell graph answered within 0 s: start one with {start}"
    assert "graph.log" not in str(err.value)
