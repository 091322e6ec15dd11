"""The `kalm` entry point: every subcommand has --help; user errors are one line that says what to fix."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from kalm_cell.cli import SUBCOMMANDS

ROOT = Path(__file__).resolve().parents[2]


def _kalm(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "kalm_cell.cli", *args], capture_output=True, text=True,
                          timeout=120, env=env, cwd=ROOT)


def test_top_level_help_lists_every_subcommand():
    result = _kalm("--help")
    assert result.returncode == 0
    for name in SUBCOMMANDS:
        assert name in result.stdout


@pytest.mark.parametrize("name", sorted(SUBCOMMANDS))
def test_every_subcommand_has_help(name):
    result = _kalm(name, "--help")
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("usage: kalm " + name)


def test_missing_interface_build_is_a_one_line_fix():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in env.get("PYTHONPATH", "").split(os.pathsep)
                                        if "ros2_ws/install" not in p)
    result = _kalm("interfaces", env=env)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1, result.stderr
    assert "kalm_msgs interfaces are not built" in result.stderr and "make setup" in result.stderr


def test_a_bad_blas_thread_count_is_a_one_line_error():
    result = _kalm("interfaces", env={**os.environ, "KALM_BLAS_THREADS": "many"})
    assert result.returncode == 2
    assert result.stderr == "kalm interfaces: error: KALM_BLAS_THREADS must be a whole number, got 'many'\n"


def test_interfaces_present_after_setup():
    result = _kalm("interfaces")
    assert result.returncode == 0, result.stderr
    assert "kalm_msgs.action" in result.stdout


def test_test_runner_treats_no_tests_as_failure(tmp_path):
    empty = tmp_path / "test_nothing_here"
    empty.mkdir()
    result = subprocess.run(["bash", str(ROOT / "scripts" / "run_tests.sh"), str(empty)], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 1
    assert "collected no tests" in result.stderr


def test_bench_cell_names_unknown_tasks_and_bad_counts(tmp_path, capsys):
    from kalm_cell.cli import main

    assert main(["bench", "cell", "--tasks", "drawer-open,fly", "--out", str(tmp_path)]) == 2
    assert "unknown task(s) ['fly']" in capsys.readouterr().err
    assert main(["bench", "cell", "--demos", "1", "--out", str(tmp_path)]) == 2
    assert "--demos must be >= 2" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # nothing recorded before the arguments were checked
