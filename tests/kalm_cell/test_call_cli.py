"""`kalm call distill|run|detect` against a running graph, and `kalm run` beside one (issue 30: the README's
launch-then-run collided, and calling /kalm/distill took undocumented Python).

The graph is tests/kalm_cell/cell_standin.py, a real rclpy node process serving the cell's names: un-namespaced
(the cell), under /slow (stages of 5 s, for Ctrl-C mid-goal) and under /part (only /kalm/detect_keypoints: part of
a cell). Every command runs as a user runs it, `python -m kalm_cell.cli ...` in its own process.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.processes import ROOT, read_records, start_process, stop_process, wait_for_graph

pytestmark = pytest.mark.graph
STANDIN = [sys.executable, "-m", "tests.kalm_cell.cell_standin", "--ros-args"]


def _skill(path: Path) -> Path:
    """A skill directory as `kalm run` checks it (the stand-in, not a policy node, serves it)."""
    (path / "policy").mkdir(parents=True)
    (path / "skill.json").write_text(json.dumps({"format": 1, "name": path.name}))
    (path / "policy" / "checkpoint.pt").write_bytes(b"not read by kalm run")
    return path


@pytest.fixture(scope="module")
def graph(tmp_path_factory, graph_domain):
    tmp = tmp_path_factory.mktemp("call")
    skill = _skill(tmp / "cell" / "drawer-open")
    records = {name: tmp / f"{name}.jsonl" for name in ("cell", "slow", "part")}
    processes = {
        "cell": start_process([*STANDIN, "-p", f"record:={records['cell']}", "-p", f"skill_dir:={skill}",
                               "-p", "delay:=0.2"], graph_domain),
        "slow": start_process([*STANDIN, "-r", "__ns:=/slow", "-p", f"record:={records['slow']}",
                               "-p", f"skill_dir:={skill}", "-p", "delay:=5.0"], graph_domain),
        "part": start_process([*STANDIN, "-r", "__ns:=/part", "-p", f"record:={records['part']}",
                               "-p", "serve:=detect"], graph_domain),
    }
    for record in records.values():
        record.touch()
    try:
        wait_for_graph(graph_domain, processes, timeout=120.0, services=[
            "/kalm/run_skill/_action/send_goal", "/kalm/distill/_action/send_goal", "/kalm/detect_keypoints",
            "/kalm/sim/reset", "/slow/kalm/distill/_action/send_goal", "/slow/kalm/run_skill/_action/send_goal",
            "/part/kalm/detect_keypoints"])
        yield {"domain": graph_domain, "skill": skill, "records": records, "tmp": tmp}
    finally:
        for name, process in processes.items():
            output = stop_process(process)
            assert process.returncode == 0, f"stand-in {name} exited {process.returncode}:\n{output}"


def kalm(graph, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = dict(os.environ, ROS_DOMAIN_ID=str(graph["domain"]), PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "kalm_cell.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=env)


def records(graph, name: str, kind: str) -> list[dict]:
    return [r for r in read_records(graph["records"][name]) if r.get("action", r.get("service")) == kind]


def test_call_detect_prints_each_keypoint_or_why_it_was_not_found(graph):
    result = kalm(graph, "call", "detect")
    assert result.returncode == 0, result.stdout + result.stderr
    lines = result.stdout.splitlines()
    assert lines[0] == "2/3 keypoints of skill 'drawer-open' in frame 'base': 2 of 3 keypoints matched"
    assert lines[1:] == ["  keypoint 0: (0.500, 0.000, 0.200) m, score 0.90",
                         "  keypoint 1: (0.550, 0.050, 0.200) m, score 0.90",
                         "  keypoint 2: not found: no match above the score threshold"]
    assert records(graph, "cell", "detect_keypoints")[-1] == {"service": "detect_keypoints", "skill": "",
                                                             "use_latest": True}
    as_json = kalm(graph, "call", "detect", "--json")
    assert as_json.returncode == 0, as_json.stderr
    answer = json.loads(as_json.stdout)
    assert answer["skill"] == "drawer-open" and [k["found"] for k in answer["keypoints"]] == [True, True, False]
    assert answer["keypoints"][1]["position"] == pytest.approx([0.55, 0.05, 0.2])


def test_call_run_prints_the_feedback_as_it_comes_and_the_result(graph):
    result = kalm(graph, "call", "run", str(graph["skill"]), "--trials", "2")  # a skill directory: its name
    assert result.returncode == 0, result.stdout + result.stderr
    lines = result.stdout.splitlines()
    stages = [line.split(" (")[0] for line in lines if line.startswith("trial ")]
    assert stages == [f"trial {t}: {s}: started" for t in (1, 2) for s in ("detect", "sample", "feasibility",
                                                                           "execute")]
    assert lines[-1] == ("2/2 trial(s) succeeded; last trial: detect 0.2 s, sample 0.2 s, feasibility 0.2 s, "
                         "execute 0.2 s")
    assert records(graph, "cell", "run_skill")[-1] == {"action": "run_skill", "skill": "drawer-open", "trials": 2,
                                                      "dry_run": False, "ended": "succeeded"}


def test_call_run_of_a_skill_the_cell_did_not_load_fails_with_the_servers_reason(graph):
    result = kalm(graph, "call", "run", "lever-pull", "--dry-run")
    assert result.returncode == 1, result.stdout + result.stderr
    assert "0/0 trial(s) succeeded (dry run)" in result.stdout
    assert "failed: skill 'lever-pull' is not loaded (loaded: 'drawer-open')" in result.stderr


def test_call_distill_sends_absolute_paths_and_prints_progress_and_result(graph, tmp_path):
    demos = tmp_path / "demos"
    demos.mkdir()
    out = Path(os.path.relpath(tmp_path / "skills" / "drawer-open", ROOT))  # relative to the CLI's cwd
    result = kalm(graph, "call", "distill", "--task", "open the top drawer", "--demos", str(demos), "--out", str(out))
    assert result.returncode == 0, result.stdout + result.stderr
    progress = [line for line in result.stdout.splitlines() if line.startswith("[")]
    assert progress == ["[ 25.0%] load_demos: 1 demos", "[ 50.0%] propose: 1 demos", "[ 75.0%] verify: 1 demos",
                        "[100.0%] write: 1 demos"]
    skill = tmp_path / "skills" / "drawer-open"
    assert f"8 keypoints -> {skill} (report: {skill / 'report.md'})" in result.stdout
    assert f"next: kalm train {skill}" in result.stdout
    sent = records(graph, "cell", "distill")[-1]
    assert sent["demo_paths"] == [str(demos)] and sent["output_dir"] == str(skill)
    assert sent["skill_name"] == "drawer-open" and sent["task"] == "open the top drawer"


@pytest.mark.parametrize(("verb", "args", "stage"), [
    ("distill", ["--task", "t", "--demos", "demos/x", "--out", "/tmp/kalm-never-written"], "propose"),
    ("run", ["drawer-open"], "sample"),
])
def test_ctrl_c_cancels_the_goal_waits_for_the_answer_and_exits_130(graph, verb, args, stage):
    env_domain = graph["domain"]
    process = start_process([sys.executable, "-m", "kalm_cell.cli", "call", verb, "--namespace", "slow", *args],
                            env_domain)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(process.stdout), daemon=True)
    reader.start()
    deadline = time.monotonic() + 60
    while not any(("load_demos" if verb == "distill" else "detect") in line for line in lines):
        assert process.poll() is None and time.monotonic() < deadline, "".join(lines)
        time.sleep(0.05)
    time.sleep(0.5)
    process.send_signal(signal.SIGINT)  # during the first stage: the stand-in checks for a cancel between stages
    interrupted = time.monotonic()
    assert process.wait(timeout=30) == 130, "".join(lines)
    reader.join(timeout=5)
    output = "".join(lines)
    action = "/slow/kalm/distill" if verb == "distill" else "/slow/kalm/run_skill"
    assert f"kalm call {verb}: interrupted: {action}: goal cancelled (cancelled during {stage})" in output
    assert time.monotonic() - interrupted < 15  # the first stage's 5 s, then the cancelled result
    ended = records(graph, "slow", "distill" if verb == "distill" else "run_skill")[-1]
    assert ended["ended"] == "canceled" and ended["stage"] == stage


def test_call_without_a_server_names_what_to_launch(graph):
    result = kalm(graph, "call", "distill", "--namespace", "nobody", "--server-wait", "1", "--task", "t",
                  "--demos", "d", "--out", "skills/x")
    assert result.returncode == 2
    assert ("kalm call: error: action /nobody/kalm/distill has no server (waited 1 s): start it with "
            "`kalm launch kalm_bringup distill.launch.yaml` (and namespace:=nobody)") in result.stderr
    result = kalm(graph, "call", "run", "--namespace", "nobody", "--server-wait", "1")
    assert result.returncode == 2
    assert ("action /nobody/kalm/run_skill has no server (waited 1 s): start it with `kalm launch kalm_bringup "
            "sim_cell.launch.yaml skill_dir:=SKILL_DIR` (and namespace:=nobody)") in result.stderr


def test_kalm_run_uses_the_running_cell_instead_of_launching_a_second_graph(graph, tmp_path):
    out = tmp_path / "run"
    before = len(records(graph, "cell", "run_skill"))
    result = kalm(graph, "run", str(graph["skill"]), "--trials", "2", "--out", str(out), timeout=240)
    assert result.returncode == 0, result.stdout + result.stderr
    assert ("a cell graph is already running (/kalm/run_skill served by /cell_standin): using it, as with "
            "--no-launch; it keeps running afterwards") in result.stdout
    assert "2/2 successful" in result.stdout
    assert not (out / "graph.log").exists(), "kalm run launched a graph"
    goals = records(graph, "cell", "run_skill")[before:]
    assert [g["dry_run"] for g in goals] == [True, False, False]  # the first-frame check, then the two trials
    assert [r["seed"] for r in records(graph, "cell", "reset")][-3:] == [1000, 1000, 1001]


def test_kalm_run_refuses_a_running_cell_with_another_skill_with_the_command_to_use(graph, tmp_path):
    other = _skill(tmp_path / "mine" / "drawer-open")
    out = tmp_path / "run"
    before = len(records(graph, "cell", "run_skill"))
    result = kalm(graph, "run", str(other), "--out", str(out))
    assert result.returncode == 2, result.stdout + result.stderr
    assert (f"a cell graph is already running on these names with skill_dir:={graph['skill']} (/cell_standin): "
            f"`kalm run` does not start a second graph beside it. Run that skill on it with "
            f"`kalm run {graph['skill']} --no-launch`, or stop it") in result.stderr
    assert f"and run `kalm run {other}` again" in result.stderr
    assert not (out / "graph.log").exists() and len(records(graph, "cell", "run_skill")) == before


def test_kalm_run_refuses_part_of_a_cell_naming_what_serves_it(graph, tmp_path):
    out = tmp_path / "run"
    result = kalm(graph, "run", str(graph["skill"]), "--namespace", "part", "--out", str(out))
    assert result.returncode == 2, result.stdout + result.stderr
    assert ("part of a cell is already running on these names (/part/kalm/detect_keypoints (/part/cell_standin); "
            "not served: /part/kalm/run_skill, ") in result.stderr
    assert f"`kalm run {graph['skill']} --no-launch --namespace part`" in result.stderr
    assert not (out / "graph.log").exists()
