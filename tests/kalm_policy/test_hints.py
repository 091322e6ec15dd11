"""Hints that point to the right place (issue 30: the policy node's hint for a missing checkpoint named the skill
folder's grandparent, from a `parent.parent` on a path that was not SKILL_DIR/policy/checkpoint.pt)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from kalm_policy.base import resolve_checkpoint, train_command
from kalm_policy.config import PolicyError

ROOT = Path(__file__).resolve().parents[2]


def test_a_skill_directory_that_does_not_exist_is_named_with_how_to_make_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(PolicyError) as err:
        resolve_checkpoint(Path("runs/x-demo/skills/drawer-open"))
    assert str(err.value) == (
        f"no policy checkpoint at runs/x-demo/skills/drawer-open (in {tmp_path}): there is no skill directory "
        "runs/x-demo/skills/drawer-open: distil one with `kalm distill --task TEXT --demos BAGS --out "
        "runs/x-demo/skills/drawer-open`, then `kalm train runs/x-demo/skills/drawer-open`")


def test_a_skill_without_checkpoint_names_itself_whichever_path_was_given(tmp_path):
    skill = tmp_path / "skills" / "drawer-open"
    skill.mkdir(parents=True)
    for given in (skill, skill / "policy" / "checkpoint.pt"):
        with pytest.raises(PolicyError) as err:
            resolve_checkpoint(given)
        assert str(err.value) == (f"no policy checkpoint at {skill / 'policy' / 'checkpoint.pt'}: train one with "
                                  f"`kalm train {skill}`")
    assert train_command(skill / "policy" / "checkpoint.pt", overwrite=True) == f"`kalm train {skill} --overwrite`"
    assert train_command(tmp_path / "loose.pt") == "`kalm train SKILL_DIR`"  # not inside a skill: no guess


def test_the_policy_node_names_the_skill_directory_it_was_given(tmp_path):
    """The node as the launch file starts it, with a skill_dir that has skill.json but was never trained."""
    skill = tmp_path / "runs" / "20260101-demo" / "skills" / "drawer-open"
    skill.mkdir(parents=True)
    (skill / "skill.json").write_text(json.dumps({"name": "drawer-open"}))
    result = subprocess.run([sys.executable, "-m", "kalm_policy.node", "--ros-args", "-p", f"skill_dir:={skill}"],
                            cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stdout + result.stderr
    assert f"train one with `kalm train {skill}`" in result.stderr
    assert f"`kalm train {skill.parent}`" not in result.stderr and "Traceback" not in result.stderr
