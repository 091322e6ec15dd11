"""`kalm export-demos`: the CLI step between `kalm distill` and `kalm train` for bags recorded on a cell (issue 30:
docs/robot.md's distill -> train route stopped at "no demo .npz files": only `make demo` exported them)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from kalm_cell.cli import main
from tests.kalm_cell.test_skill_demos import _write_demo


@pytest.fixture
def distilled(tmp_path):
    """Three demo bags and a skill directory whose skill.json records the distilled order (seed demo first)."""
    demos = tmp_path / "demos"
    for index in range(3):
        _write_demo(demos / f"demo_{index}", with_tool_pose=index != 1, steps=10 + index)
    skill = tmp_path / "skills" / "drawer-open"
    skill.mkdir(parents=True)
    (skill / "skill.json").write_text(json.dumps({"name": "drawer-open", "demo_names": ["demo_2", "demo_0",
                                                                                          "demo_1"]}))
    return demos, skill


def test_export_writes_the_training_demos_kalm_train_reads(distilled, capsys):
    demos, skill = distilled
    assert main(["export-demos", str(skill), "--demos", str(demos)]) == 0
    assert capsys.readouterr().out.strip() == (f"exported 3 training demo(s) to {skill / 'demos'}; next: kalm train "
                                               f"{skill}")
    files = sorted((skill / "demos").glob("*.npz"))
    assert [f.name for f in files] == ["demo_00.npz", "demo_01.npz", "demo_02.npz"]
    with np.load(files[2]) as demo:  # bag demo_2: row 0 of the distilled matches, 12 tool poses
        assert int(demo["demo_index"]) == 0 and demo["ee_poses"].shape == (12, 4, 4)
        assert str(demo["source"]) == str(demos / "demo_2")


def test_export_refuses_to_replace_without_overwrite_and_keeps_the_old_files(distilled, capsys):
    demos, skill = distilled
    assert main(["export-demos", str(skill), "--demos", str(demos)]) == 0
    assert main(["export-demos", str(skill), "--demos", str(demos / "demo_0")]) == 2
    assert "already holds 3 training demo(s): pass --overwrite" in capsys.readouterr().err
    assert main(["export-demos", str(skill), "--demos", str(demos / "demo_0"), "--overwrite"]) == 0
    assert sorted(p.name for p in (skill / "demos").iterdir()) == ["demo_00.npz", "demo_00.npz.bak",
                                                                  "demo_01.npz.bak", "demo_02.npz.bak"]
    with np.load(skill / "demos" / "demo_00.npz") as demo:
        assert int(demo["demo_index"]) == 1  # demo_0 is the distilled order's second


def test_export_errors_name_the_command_to_run_first(distilled, tmp_path, capsys):
    demos, skill = distilled
    undistilled = tmp_path / "skills" / "other"
    undistilled.mkdir()
    assert main(["export-demos", str(undistilled), "--demos", str(demos)]) == 2
    assert (f"{undistilled}: not a distilled skill (no skill.json): run `kalm distill --task TEXT --demos {demos} "
            f"--out {undistilled}` first") in capsys.readouterr().err
    stray = tmp_path / "more" / "demo_9"
    _write_demo(stray, with_tool_pose=True)
    assert main(["export-demos", str(skill), "--demos", str(demos / "demo_0"), str(stray)]) == 2
    assert "bag(s) ['demo_9'] were not among the distilled demos" in capsys.readouterr().err
    assert not (skill / "demos").exists(), "a refused export wrote files"


def test_train_without_training_demos_says_how_to_export_them(distilled, capsys):
    _, skill = distilled
    assert main(["train", str(skill), "--quiet"]) == 2
    assert (f"no demo .npz files: export them from the bags the skill was distilled from with "
            f"`kalm export-demos {skill} --demos BAGS`") in capsys.readouterr().err
