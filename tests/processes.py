"""Child processes for graph tests: node executables and test servers, stopped with SIGINT like a user would."""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NODE_BIN = ROOT / "ros2_ws" / "install" / "kalm_bringup" / "lib" / "kalm_bringup"


def start_process(cmd: list[str]) -> subprocess.Popen:
    return subprocess.Popen([str(c) for c in cmd], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))


def node_command(executable: str, *ros_args: str) -> list[str]:
    """An installed kalm_bringup executable with `--ros-args ...`."""
    return [str(NODE_BIN / executable), "--ros-args", *ros_args]


def stop_process(process: subprocess.Popen, timeout: float = 10.0) -> str:
    """SIGINT, wait, kill if needed; returns everything the process printed."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
    try:
        output, _ = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        output, _ = process.communicate()
    return output


def read_records(path: Path) -> list[dict]:
    """JSON lines written by a fake server (what it received)."""
    return [json.loads(line) for line in path.read_text().splitlines() if line]
