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
