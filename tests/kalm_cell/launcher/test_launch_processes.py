"""`kalm launch` as a user runs it: real child processes, real rclpy nodes, real signals."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rcl_interfaces.srv import GetParameters

from tests.ros_harness import wait_for

pytestmark = pytest.mark.graph

# The smallest real node set: the planner needs no skill directory.
PLANNER_SET = """
launch:
- arg: {name: time_limit, default: "0.2"}
- node:
    pkg: kalm_bringup
    exec: kalm_planner
    name: planner
    namespace: launchtest
    param:
    - {name: planning_time_limit, value: "$(var time_limit)"}
"""


def _kalm_launch(path: Path, *arguments: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "kalm_cell.cli", "launch", str(path), *arguments],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_argument_reaches_node_parameter_and_sigint_stops_cleanly(tmp_path, ros):
    path = tmp_path / "planner.launch.yaml"
    path.write_text(PLANNER_SET)
    launch = _kalm_launch(path, "time_limit:=0.35")
    try:
        answer = ros.call(GetParameters, "/launchtest/planner/get_parameters",
                          GetParameters.Request(names=["planning_time_limit"]), timeout=30, appear_timeout=60)
        assert [value.double_value for value in answer.values] == [0.35]
        launch.send_signal(signal.SIGINT)
        started = time.monotonic()
        output, _ = launch.communicate(timeout=10)
        assert time.monotonic() - started < 5.0, output
    finally:
        if launch.poll() is None:
            launch.kill()
    assert launch.returncode == 0, output
    assert "SIGTERM" not in output and "SIGKILL" not in output, output  # stopped at the SIGINT stage
    assert "[planner]" in output  # prefixed child output


def test_required_node_crash_stops_the_set_and_fails_naming_it(tmp_path, test_prefix):
    path = tmp_path / "crash.launch.yaml"
    path.write_text(PLANNER_SET + """
- node: {pkg: kalm_test_nodes, exec: crasher, name: flaky_driver, args: "0.5", on_exit: shutdown}
""")
    launch = _kalm_launch(path)
    try:
        output, _ = launch.communicate(timeout=30)
    finally:
        if launch.poll() is None:
            launch.kill()
    assert launch.returncode != 0
    assert "required process 'flaky_driver' exited with code 3" in output
    assert "planner stopped" in output  # the rest of the set was brought down


def test_bad_launch_file_is_one_line_error(tmp_path):
    path = tmp_path / "bad.launch.yaml"
    path.write_text("launch: [{node: {pkg: kalm_bringup, exec: no_such_node}}]")
    result = subprocess.run([sys.executable, "-m", "kalm_cell.cli", "launch", str(path)], capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "has no executable 'no_such_node'" in result.stderr
    assert "Traceback" not in result.stderr


def test_unknown_node_key_is_a_one_line_error_naming_file_and_key(tmp_path):
    path = tmp_path / "respawn.launch.yaml"
    path.write_text("launch: [{node: {pkg: kalm_bringup, exec: kalm_planner, respawn: 'true'}}]")
    result = subprocess.run([sys.executable, "-m", "kalm_cell.cli", "launch", str(path), "--print"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert str(path) in result.stderr and "unsupported key(s) ['respawn']" in result.stderr


def test_shipped_launch_file_resolves_from_the_installed_package():
    result = subprocess.run([sys.executable, "-m", "kalm_cell.cli", "launch", "kalm_bringup", "distill.launch.yaml",
                             "skills_root:=x", "--print"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "share/kalm_bringup/config/perception.yaml" in result.stdout
    assert "lib/kalm_bringup/kalm_distill" in result.stdout and "-p skills_root:=x" in result.stdout


def test_process_ignoring_sigint_is_escalated_to_sigterm(tmp_path):
    stubborn = ("import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); print('up', flush=True); "
                "time.sleep(60)")
    path = tmp_path / "stubborn.launch.yaml"
    path.write_text(f'launch:\n- executable: {{cmd: "{sys.executable} -c \\"{stubborn}\\"", name: stubborn}}\n')
    launch = subprocess.Popen([sys.executable, "-m", "kalm_cell.cli", "launch", str(path), "--sigint-timeout", "0.5"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        time.sleep(2.0)
        launch.send_signal(signal.SIGINT)
        output, _ = launch.communicate(timeout=20)
    finally:
        if launch.poll() is None:
            launch.kill()
    assert "[stubborn] up" in output
    assert "sending SIGTERM to stubborn" in output and "SIGKILL" not in output
    assert launch.returncode == 0


def test_a_killed_launcher_takes_its_children_with_it(tmp_path):
    pid_file = tmp_path / "child.pid"
    child = f"import os, time; open('{pid_file}', 'w').write(str(os.getpid())); time.sleep(120)"
    path = tmp_path / "orphan.launch.yaml"
    path.write_text(f'launch:\n- executable: {{cmd: "{sys.executable} -c \\"{child}\\"", name: sleeper}}\n')
    launch = subprocess.Popen([sys.executable, "-m", "kalm_cell.cli", "launch", str(path)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert wait_for(lambda: pid_file.exists() and pid_file.read_text(), timeout=60), "the child never started"
        pid = int(pid_file.read_text())
        launch.kill()
        launch.wait(timeout=10)

        def gone() -> bool:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                return True
            return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"  # exited, not yet reaped

        assert wait_for(gone, timeout=10), "the child outlived its SIGKILLed launcher"
    finally:
        if launch.poll() is None:
            launch.kill()


def test_a_second_launch_on_the_same_node_names_is_refused_naming_them(tmp_path, ros):
    path = tmp_path / "planner.launch.yaml"
    path.write_text(PLANNER_SET)
    first = _kalm_launch(path)
    try:
        ros.call(GetParameters, "/launchtest/planner/get_parameters", GetParameters.Request(names=["use_sim_time"]),
                 timeout=30, appear_timeout=60)
        second = subprocess.run([sys.executable, "-m", "kalm_cell.cli", "launch", str(path)], capture_output=True,
                                text=True, timeout=60)
        assert second.returncode == 2, second.stdout + second.stderr
        line = f"kalm launch: error: {path}: node(s) /launchtest/planner already run on ROS domain"
        assert second.stderr.startswith(line) and len(second.stderr.splitlines()) == 1, second.stderr
        assert "--beside-running" in second.stderr and "Traceback" not in second.stderr
        assert first.poll() is None  # the running graph is left alone
    finally:
        first.send_signal(signal.SIGINT)
        try:
            first.communicate(timeout=15)
        finally:
            if first.poll() is None:
                first.kill()
