"""scripts/setup_venv.sh says what it installs and how far it is, and still installs exactly the lock.

The script runs in a copy of the repository's set-up files whose `.venv/bin/python` is a stand-in that records
each pip call (so nothing is downloaded); the real script and the real lock are used."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

from scripts.install_groups import GROUPS, REST, name_of, requirements, split

ROOT = Path(__file__).resolve().parents[1]
STAND_IN = """#!/usr/bin/env bash
# records a pip call: its arguments, then the requirement file it was given
echo "CALL $*" >> "$(dirname "$0")/../../pip_calls.log"
while [ $# -gt 0 ]; do
  if [ "$1" = "-r" ]; then cat "$2" >> "$(dirname "$0")/../../pip_calls.log"; fi
  shift
done
"""


def _copy(tmp_path: Path) -> Path:
    root = tmp_path / "repo"
    for name in ("scripts/setup_venv.sh", "scripts/install_groups.py", "requirements/lock.txt", "pyproject.toml"):
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / name, root / name)
    python = root / ".venv" / "bin" / "python"
    python.parent.mkdir(parents=True)
    python.write_text(STAND_IN)
    python.chmod(0o755)
    return root


def test_every_locked_requirement_is_in_exactly_one_group_and_the_largest_stand_alone():
    lines = requirements((ROOT / "requirements" / "lock.txt").read_text())
    groups = split(lines)
    installed = [line for _, members in groups for line in members]
    assert sorted(installed) == sorted(lines) and len(installed) == len(set(installed))
    labels = dict(groups)
    assert [name_of(r) for r in labels[GROUPS[0][0]]] == ["torch"]
    assert all(name_of(r).startswith("ros-") for r in labels["ROS 2 Jazzy wheels"])
    assert "numpy" in {name_of(r) for r in labels[REST]}


def test_set_up_prints_each_group_with_its_count_and_progress_and_installs_the_whole_lock(tmp_path):
    root = _copy(tmp_path)
    result = subprocess.run(["bash", "scripts/setup_venv.sh"], cwd=root, capture_output=True, text=True,
                            timeout=120, env={**os.environ, "PYTHON": sys.executable}, stdin=subprocess.DEVNULL)
    assert result.returncode == 0, result.stderr
    lock = requirements((root / "requirements" / "lock.txt").read_text())
    groups = split(lock)
    out = result.stdout.splitlines()
    assert out[0] == (f"setup: installing {len(lock)} pinned Python packages into .venv in {len(groups)} groups "
                      "(first time: several minutes)")
    progress = [line for line in out if re.match(r"setup: \[\d+/\d+\]", line)]
    done = 0
    for number, ((label, members), line) in enumerate(zip(groups, progress, strict=True), start=1):
        assert line.startswith(f"setup: [{number}/{len(groups)}] {label}: {len(members)} package(s) "
                               f"({done} of {len(lock)} done, "), line
        done += len(members)
    assert sum("done in" in line for line in out) == len(groups)
    assert out[-1].startswith("setup: Python packages ready in ") and out[-1].endswith(f"({len(lock)} packages)")
    log = (root / "pip_calls.log").read_text().splitlines()
    installed = [line for line in log if not line.startswith("CALL ")]
    assert sorted(installed) == sorted(lock)  # every locked requirement, once
    calls = [line for line in log if line.startswith("CALL ")]
    assert all("--no-deps" in call for call in calls[1:]) and "-q" in calls[0]  # not a terminal: pip is quiet
    assert calls[-1].endswith("-e .") and (root / ".stamps" / "venv").is_file()
    again = subprocess.run(["bash", "scripts/setup_venv.sh"], cwd=root, capture_output=True, text=True, timeout=60,
                           env={**os.environ, "PYTHON": sys.executable})
    assert again.returncode == 0 and again.stdout == ""  # unchanged lock: nothing to do
