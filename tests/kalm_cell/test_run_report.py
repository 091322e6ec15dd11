import json

import numpy as np
import pytest

from kalm_cell.cell_client import TrialRecord
from kalm_cell.report import stage_summary, write_run_report
from kalm_cell.run_cli import skill_identity
from kalm_runtime.errors import CliError


def _trials():
    return [TrialRecord(1000, True, True, "", [0.5, 0.2, 0.1, 3.0], 4.0),
            TrialRecord(1001, False, False, "detect: perception: 0/8 keypoints found", [2.0, 0.0, 0.0, 0.0], 2.0),
            TrialRecord(1002, True, True, "", [0.7, 0.4, 0.3, 5.0], 6.5)]


def test_stage_summary_uses_only_trials_that_reached_a_stage():
    summary = stage_summary(_trials())
    assert summary["detect"] == pytest.approx(0.7)
    assert summary["sample"] == pytest.approx(0.3)  # the failed trial never sampled
    assert summary["decision (detect + sample + feasibility)"] == pytest.approx(np.median([0.8, 1.4]))


def test_report_files_and_table(tmp_path):
    skill = tmp_path / "skill"
    skill.mkdir()
    views = {"keypoints": np.zeros((2, 3)), "candidates": [np.random.default_rng(0).normal(size=(48, 3))] * 3,
             "chosen": 1}
    report = write_run_report(tmp_path / "run", "drawer-open", skill, _trials(), views, np.zeros((10, 3)))
    text = report.read_text()
    assert "| drawer-open | 3 | 2 | 66.7 |" in text and "0/8 keypoints found" in text
    for name in ("results.json", "table.md", "trajectories.png", "success.png"):
        assert (tmp_path / "run" / name).stat().st_size > 0
    assert json.loads((tmp_path / "run" / "results.json").read_text())["success_rate"] == pytest.approx(2 / 3)


def test_skill_identity_needs_distilled_and_trained_skill(tmp_path):
    skill = tmp_path / "drawer-open"
    skill.mkdir()
    with pytest.raises(CliError, match=r"\(no skill.json\): run `kalm distill` first"):
        skill_identity(skill, None)
    (skill / "skill.json").write_text(json.dumps({"name": "drawer-open"}))
    with pytest.raises(CliError, match="run `kalm train"):
        skill_identity(skill, None)
    (skill / "policy").mkdir()
    (skill / "policy" / "checkpoint.pt").write_bytes(b"x")
    assert skill_identity(skill, None) == ("drawer-open", "drawer-open")
    other = tmp_path / "my-skill"
    other.mkdir()
    (other / "skill.json").write_text("{}")
    (other / "policy").mkdir()
    (other / "policy" / "checkpoint.pt").write_bytes(b"x")
    with pytest.raises(CliError, match="give --task"):
        skill_identity(other, None)


class FakeCell:
    """The CellClient surface `run_trials` uses: `good` trials, then the policy node is lost."""

    def __init__(self, out, good: int):
        self.out, self.good, self.trials = out, good, 0
        self.markers, self.tool_path = None, []

    def __enter__(self):
        return self

    def __exit__(self, *_):
        pass

    def wait_for_graph(self, timeout=120.0, simulator=True):
        pass

    def reset(self, task, seed, settle=1.0, also=None):
        pass

    def run_trial(self, skill, seed, dry_run=False, also=None, **_):
        from kalm_cell.cell_client import NodeGone

        if dry_run:  # the first-frame check
            return TrialRecord(seed, True, True, "dry run")
        if self.trials:  # every finished trial is on disk before the next one starts
            written = json.loads((self.out / "results.json").read_text())["trials"]
            assert [t["seed"] for t in written] == list(range(1000, 1000 + self.trials))
        if self.trials == self.good:
            raise NodeGone("node /kalm_policy (serving service /kalm/sample_trajectories) left the graph: it stopped "
                           "or crashed", node="/kalm_policy")
        self.trials += 1
        return TrialRecord(seed, True, True, "", [0.1, 0.1, 0.1, 1.0], 2.0)


def test_a_lost_node_stops_the_run_naming_it_and_keeps_the_finished_trials(tmp_path, monkeypatch):
    from kalm_cell import cell_client
    from kalm_cell.run_cli import run_trials

    out = tmp_path / "run"
    monkeypatch.setattr(cell_client, "CellClient", lambda namespace="": FakeCell(out, good=2))
    with pytest.raises(CliError, match=r"lost a node: node /kalm_policy .* the 2 finished trial\(s\) are in"):
        run_trials(tmp_path, "drawer-open", "drawer-open", 5, 1000, False, out, launch=False)
    results = json.loads((out / "results.json").read_text())
    assert [t["seed"] for t in results["trials"]] == [1000, 1001] and "/kalm_policy" in results["error"]
    assert "The run stopped after 2 trial(s):** node /kalm_policy" in (out / "report.md").read_text()
    assert not [p.name for p in out.iterdir() if ".tmp" in p.name or p.suffix == ".bak"]


GRAPH_LOG = """[kalm launch] started kalm_policy (pid 4242) [required]
[kalm_policy    ] Traceback (most recent call last):
[kalm_policy    ]   File "kalm_policy/policy.py", line 40, in load
[kalm_policy    ] RuntimeError: PytorchStreamReader failed reading zip archive: failed finding central directory
[kalm_planner   ] [INFO] [kalm_planner]: ready
[kalm launch] kalm_policy exited with code 1
[kalm launch] required process 'kalm_policy' exited with code 1: stopping all
"""


def test_launch_watch_names_the_exited_node_and_its_error(tmp_path):
    from kalm_cell.cell_client import NodeGone
    from kalm_cell.run_cli import LaunchWatch

    log = tmp_path / "graph.log"
    log.write_text(GRAPH_LOG.split("[kalm launch] kalm_policy exited")[0])
    watch = LaunchWatch(log, None)
    assert watch() is None  # still running
    lost = NodeGone("node /kalm_policy (serving service /kalm/sample_trajectories) left the graph",
                    node="/kalm_policy")
    assert watch.explain(lost).endswith("left the graph (kalm_policy logged: RuntimeError: PytorchStreamReader "
                                        "failed reading zip archive: failed finding central directory)")
    log.write_text(GRAPH_LOG)
    fault = watch()
    assert fault.node == "kalm_policy"
    assert str(fault) == (f"kalm_policy exited with code 1: RuntimeError: PytorchStreamReader failed reading zip "
                          f"archive: failed finding central directory (see {log})")
    log.write_text("[kalm_planner] kalm_planner: parameter planning_time_limit: must be finite, got nan\n"
                   "[kalm launch] kalm_planner exited with code 2\n")
    assert str(watch()) == (f"kalm_planner exited with code 2: kalm_planner: parameter planning_time_limit: must be "
                            f"finite, got nan (see {log})")  # no error-like line: its last one
