"""Every benchmark follows one CLI pattern: `python -m benchmarks.<name>`, `main(argv) -> int`, `--help`."""

from __future__ import annotations

import importlib
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import benchmarks

ROOT = Path(__file__).resolve().parents[2]
MODULES = sorted(info.name for info in pkgutil.iter_modules(benchmarks.__path__))
# Shared scene code imported by the benchmarks, not run on its own.
LIBRARIES = ("perception_metaworld", "metaworld_bodies")
RUNNABLE = [name for name in MODULES if name not in LIBRARIES]


def test_there_are_benchmarks_and_libraries_are_used():
    assert len(RUNNABLE) >= 10
    sources = "".join((ROOT / "benchmarks" / f"{name}.py").read_text() for name in RUNNABLE)
    for library in LIBRARIES:
        assert f"from benchmarks.{library} import" in sources, f"benchmarks/{library}.py is imported by nothing"


@pytest.mark.parametrize("name", RUNNABLE)
def test_main_takes_argv_and_answers_help(name, capsys):
    module = importlib.import_module(f"benchmarks.{name}")
    with pytest.raises(SystemExit) as stop:
        module.main(["--help"])
    assert stop.value.code == 0
    assert f"python -m benchmarks.{name}" in (module.__doc__ or ""), "the docstring gives the command that runs it"
    assert "sys.path" not in Path(module.__file__).read_text()


def test_runs_as_a_module_from_the_repository_root():
    result = subprocess.run([sys.executable, "-m", "benchmarks.generalized_icp", "--help"], cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "usage:" in result.stdout
