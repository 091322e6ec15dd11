"""Child processes for graph tests: node executables and test servers, stopped with SIGINT like a user would."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
from pathlib import Path

from kalm_runtime.processes import stop_process as kalm_stop_process

ROOT = Path(__file__).resolve().parents[1]
NODE_BIN = ROOT / "ros2_ws" / "install" / "kalm_bringup" / "lib" / "kalm_bringup"


def start_process(cmd: list[str], domain_id: int | None = None) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    return subprocess.Popen([str(c) for c in cmd], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env)


def node_command(executable: str, *ros_args: str) -> list[str]:
    """An installed kalm_bringup executable with `--ros-args ...`."""
    return [str(NODE_BIN / executable), "--ros-args", *ros_args]


def stop_process(process: subprocess.Popen, timeout: float = 10.0) -> str:
    """SIGINT, wait, kill if needed; returns everything the process printed."""
    return kalm_stop_process(process, timeout)


@contextlib.contextmanager
def running_graph(domain: int, commands: dict[str, list], services: list[str], ends_ok=lambda name, rc: rc in (0, -9),
                  timeout: float = 60.0, stop_timeout: float = 10.0):
    """The processes of `commands` started in `domain`, once every service in `services` is served (within
    `timeout` s); stopped on exit, each checked with `ends_ok(name, returncode)` (the test fails naming one that
    ended otherwise)."""
    processes = {name: start_process(cmd, domain) for name, cmd in commands.items()}
    try:
        wait_for_graph(domain, processes, services=services, timeout=timeout)
        yield processes
    finally:
        outputs = {name: stop_process(process, stop_timeout) for name, process in processes.items()}
    for name, process in processes.items():
        assert ends_ok(name, process.returncode), f"{name} exited {process.returncode}:\n{outputs[name]}"


def read_records(path: Path) -> list[dict]:
    """JSON lines written by a fake server (what it received)."""
    return [json.loads(line) for line in path.read_text().splitlines() if line]


def wait_for_graph(domain: int, processes: dict[str, subprocess.Popen], services: list[str],
                   timeout: float = 60.0) -> None:
    """Block until every service (actions: their `/_action/send_goal`) has a server in `domain`; fail the test,
    with the output of any process that died, if that takes longer than `timeout`. (A name in the graph's service
    list is not enough: a client alone puts it there.)"""
    import pytest

    from tests.ros_harness import RosHarness, wait_for

    probe = RosHarness("graph_probe", domain_id=domain)
    try:
        def up() -> bool:
            return all(probe.node.count_services(service) > 0 for service in services)

        if not wait_for(up, timeout, period=0.2):
            dead = {n: stop_process(p) for n, p in processes.items() if p.poll() is not None}
            pytest.fail(f"graph not up after {timeout} s; exited: {dead}")
    finally:
        probe.close()


@contextlib.contextmanager
def running(cmd: list, domain_id: int | None = None, stop_timeout: float = 15.0):
    """A server process for the duration of a fixture; on exit it is stopped with SIGINT and must exit 0."""
    process = start_process(cmd, domain_id)
    try:
        yield process
    finally:
        output = stop_process(process, stop_timeout)
    assert process.returncode == 0, f"{cmd[0]} exited {process.returncode}:\n{output}"
