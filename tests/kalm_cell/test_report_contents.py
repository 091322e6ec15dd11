"""What `kalm run`'s report shows: a reason for every trial (by how much a missed task was missed), failures
grouped by cause, the time per stage of every trial, a trajectory plot with every element in its legend, the
skill's loss curve and the distilled keypoint pictures that are what they say."""

from __future__ import annotations

import json

import numpy as np
import pytest
from matplotlib.colors import to_hex

from kalm_cell.cell_client import TrialRecord
from kalm_cell.report import failure_cause, skill_pictures, trajectory_figure, trial_reason, write_run_report

SHORT = "drawer opening 0.040 m; success needs >= 0.130 m (goal 0.160 m +- 0.030 m): 0.090 m short"


@pytest.mark.parametrize("executive_success, executive_reason, summary, task_success, expected", [
    (True, "skill executed: candidate 2 of 16", SHORT, False, f"task not achieved: {SHORT}"),
    (True, "skill executed: candidate 2 of 16", "drawer opening 0.150 m; ...: met", True,
     "task achieved: drawer opening 0.150 m; ...: met"),
    (False, "detect: only 2 of 8 keypoints found (need 3)", SHORT, False,
     "detect: only 2 of 8 keypoints found (need 3)"),  # nothing moved: the task's state is no news
    (False, "execute: bridge: the arm was brought to rest", SHORT, False,
     f"execute: bridge: the arm was brought to rest; task: {SHORT}"),
    (True, "dry run: candidate 0 of 16 is feasible; nothing moved", None, True,
     "dry run: candidate 0 of 16 is feasible; nothing moved"),  # a dry run: no simulator verdict
    (True, "", None, True, "the executive reported success without a reason"),
    (False, "", None, False, "the executive reported a failure without a reason"),
    (True, "skill executed", "", False, "task not achieved: the simulator gave no account of its success condition"),
])
def test_a_trial_record_always_has_a_reason(executive_success, executive_reason, summary, task_success, expected):
    assert trial_reason(executive_success, executive_reason, summary, task_success) == expected


def _trials() -> list[TrialRecord]:
    return [TrialRecord(1000, True, True, f"task achieved: {SHORT[:20]}", [0.5, 0.2, 0.1, 3.0], 4.0),
            TrialRecord(1001, False, False, "detect: only 2 of 8 keypoints found (need 3)", [2.0, 0, 0, 0], 2.0),
            TrialRecord(1002, False, True, f"task not achieved: {SHORT}", [0.7, 0.4, 0.3, 5.0], 6.5),
            TrialRecord(1003, False, True, f"task not achieved: {SHORT}", [0.6, 0.3, 0.2, 4.0], 5.5)]


def test_failures_are_grouped_by_cause_and_every_trial_has_its_reason_and_stage_times(tmp_path):
    report = write_run_report(tmp_path / "run", "drawer-open", tmp_path / "skill", _trials()).read_text()
    assert "## Why 3 of 4 trial(s) failed" in report
    assert "| task not achieved | 2 | 1002, 1003 |" in report and "| detect | 1 | 1001 |" in report
    assert f"- seed 1002: task not achieved: {SHORT}" in report
    assert "| seed | success | executive | reason | detect s | sample s | feasibility s | motion s | total s |" \
        in report
    assert f"| 1002 | no | ok | task not achieved: {SHORT} | 0.70 | 0.40 | 0.30 | 5.00 | 6.5 |" in report
    assert "| 1001 | no | failed | detect: only 2 of 8 keypoints found (need 3) | 2.00 | - | - | - | 2.0 |" in report
    assert [failure_cause(t.reason) for t in _trials()[1:]] == ["detect", "task not achieved", "task not achieved"]


def test_trials_with_a_nudge_show_it_and_keep_it_in_the_results(tmp_path):
    nudged = _trials()[:2]
    nudged[0].perturbation = {"stage": "approach", "delay_s": 0.5, "dx": 0.061, "dy": -0.02, "dyaw_deg": -14.3,
                              "after_s": 1.62}
    nudged[1].perturbation = {"stage": "approach", "delay_s": 0.5, "error": "the trial never reached the stage"}
    report = write_run_report(tmp_path / "run", "drawer-open", tmp_path / "skill", nudged).read_text()
    assert "| total s | perturbation |" in report
    assert "| 4.0 | approach +0.5 s: (+6.1, -2.0) cm, -14.3 deg at 1.6 s |" in report
    assert "| 2.0 | approach: not applied (the trial never reached the stage) |" in report
    results = json.loads((tmp_path / "run" / "results.json").read_text())
    assert results["trials"][0]["perturbation"]["dx"] == 0.061
    plain = write_run_report(tmp_path / "plain", "drawer-open", tmp_path / "skill", _trials()).read_text()
    assert "perturbation" not in plain


def _views(rng) -> dict:
    return {"keypoints": rng.normal(size=(4, 3)), "candidates": [rng.normal(size=(48, 3)) for _ in range(3)],
            "chosen": 1}


def test_the_trajectory_plot_has_every_element_in_its_legend_and_the_chosen_path_shows_under_the_executed(tmp_path):
    rng = np.random.default_rng(0)
    views = _views(rng)
    executed = views["candidates"][1] + 0.001  # a path that follows the chosen candidate closely
    figure = trajectory_figure(views, executed)
    axes3d, top = figure.axes
    assert not axes3d.computed_zorder  # drawn in z-order, not re-sorted by depth
    legend = [text.get_text() for text in top.get_legend().get_texts()]
    assert legend == ["sampled candidates (2 not chosen)", "chosen candidate (#1)", "executed tool path",
                      "executed: start", "executed: end", "keypoints"]
    handles = top.get_legend().legend_handles
    legend_colours = {to_hex(h.get_color() if hasattr(h, "get_color") and not hasattr(h, "get_facecolor")
                             else h.get_facecolor()[0]) for h in handles}
    for axes in (axes3d, top):
        drawn = [line for line in axes.get_lines() if len(line.get_xdata())]
        assert len(drawn) == 2 + 1 + 1  # two sampled, the chosen, the executed
        assert {to_hex(line.get_color()) for line in drawn} <= legend_colours  # no element outside the legend
        for collection in axes.collections:
            assert to_hex(collection.get_facecolor()[0]) in legend_colours
        chosen = next(line for line in drawn if line.get_label() == "chosen candidate (#1)")
        path = next(line for line in drawn if line.get_label() == "executed tool path")
        assert chosen.get_linewidth() >= 4 * path.get_linewidth() and chosen.get_zorder() < path.get_zorder()
    import matplotlib.pyplot as plt

    plt.close(figure)


def _skill(tmp_path, old_seed_picture: bool = False):
    """A trained skill directory: loss curve and history, its report's keypoint and match pictures."""
    skill = tmp_path / "drawer-open"
    (skill / "policy").mkdir(parents=True)
    (skill / "policy" / "loss_curve.png").write_bytes(b"\x89PNG loss")
    (skill / "policy" / "loss.json").write_text(json.dumps({"steps": 4000, "final_loss": 0.0421}))
    (skill / "keypoints.png").write_bytes(b"\x89PNG seed with keypoints")
    lines = ["![keypoints in the seed demo demo_003](keypoints.png)"]
    if old_seed_picture:  # skills distilled before the seed got no match picture of its own
        (skill / "matches_demo0.png").write_bytes(b"\x89PNG seed with keypoints")
        lines.append("![demo 0](matches_demo0.png)")
    for k in range(5):
        (skill / f"matches_demo_00{k}.png").write_bytes(f"\x89PNG demo {k}".encode())
        lines.append(f"**demo_00{k}: {k + 3}/8 keypoints found**\n\n![demo_00{k}: {k + 3}/8 keypoints found]"
                     f"(matches_demo_00{k}.png)")
    (skill / "round1_grid.png").write_bytes(b"\x89PNG grid")  # in the skill's report, not in the run's
    (skill / "report.md").write_text("\n".join(lines + ["![grid](round1_grid.png)"]) + "\n")
    return skill


@pytest.mark.parametrize("old_seed_picture", [False, True])
def test_the_report_shows_the_loss_curve_and_the_skills_pictures_each_once(tmp_path, old_seed_picture):
    skill = _skill(tmp_path, old_seed_picture)
    pictures = skill_pictures(skill)
    assert [(caption, path.name) for caption, path in pictures] == [
        ("keypoints in the seed demo demo_003", "keypoints.png"),
        ("demo_000: 3/8 keypoints found", "matches_demo_000.png"),
        ("demo_001: 4/8 keypoints found", "matches_demo_001.png"),
        ("demo_002: 5/8 keypoints found", "matches_demo_002.png")]  # the seed's duplicate left out
    out = tmp_path / "run"
    report = write_run_report(out, "drawer-open", skill, _trials()).read_text()
    assert "## Training loss" in report and "4000 steps; final loss 0.0421" in report
    assert "![training loss](loss_curve.png)" in report
    assert (out / "loss_curve.png").read_bytes() == b"\x89PNG loss"
    assert "**demo_001: 4/8 keypoints found**" in report
    assert "![demo_001: 4/8 keypoints found](skill_matches_demo_001.png)" in report
    copied = sorted(p.name for p in out.glob("skill_*.png"))
    assert copied == ["skill_keypoints.png", "skill_matches_demo_000.png", "skill_matches_demo_001.png",
                      "skill_matches_demo_002.png"]
    assert len({(out / name).read_bytes() for name in copied}) == len(copied)  # no two pictures the same


def test_a_skill_without_a_loss_curve_or_pictures_leaves_those_sections_out(tmp_path):
    report = write_run_report(tmp_path / "run", "drawer-open", tmp_path / "nothing", _trials()).read_text()
    assert "Training loss" not in report and "Distilled keypoints" not in report
