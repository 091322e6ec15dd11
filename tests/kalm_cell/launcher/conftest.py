"""A throw-away ament prefix with test executables, found by `kalm launch` like any installed package."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

CRASHER = """\
import sys, time
print("crasher: up", flush=True)
time.sleep(float(sys.argv[1]) if len(sys.argv) > 1 else 0.5)
print("crasher: exiting with 3", flush=True)
sys.exit(3)
"""


@pytest.fixture
def test_prefix(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    prefix = tmp_path / "prefix"
    (prefix / "share" / "ament_index" / "resource_index" / "packages").mkdir(parents=True)
    (prefix / "share" / "ament_index" / "resource_index" / "packages" / "kalm_test_nodes").touch()
    (prefix / "share" / "kalm_test_nodes" / "config").mkdir(parents=True)
    lib = prefix / "lib" / "kalm_test_nodes"
    lib.mkdir(parents=True)
    crasher = lib / "crasher"
    crasher.write_text(f"#!{sys.executable}\n{CRASHER}")
    crasher.chmod(0o755)
    monkeypatch.setenv("AMENT_PREFIX_PATH", f"{prefix}{os.pathsep}{os.environ.get('AMENT_PREFIX_PATH', '')}")
    return prefix
