"""Two hosts, two cells: each cell split across two network namespaces joined by a veth pair (tests/graph/netns.py),
the robot PC (sim bridge, executive: sim_robot_pc.launch.yaml) in one, the compute box (perception, policy, planner:
compute_box.launch.yaml) in the other, DDS over UDP only with SUBNET discovery. Two cells, /cell_a and /cell_b, in
one domain.

As in tests/graph/test_trial_reasons.py, the stand-in perception and policy answer the trials (straight descents
clear of the drawer: the skill runs to its end, the drawer stays shut), the real planner, executive and sim bridge
do the rest; the real perception node runs beside them, its service renamed. cell_a is split as the launch files
split a cell by default: its executive sends the frame to detect in with each request, perception reads no camera
(the stand-in refuses a request without a frame); in cell_b the real perception node reads the camera stream
across the link (`send_frames:=false`, `camera_subscription:=true`). The trials go through `CellClient` from a
client process inside the robot namespace (`python -m benchmarks.two_hosts client`). Figures over 20 trials with
a real skill: benchmarks/two_hosts.py.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from benchmarks.two_hosts import (
    MB,
    PREFIX,
    client_command,
    client_records,
    compute_box,
    ip,
    remove_leftovers,
    robot_pc,
    run_in,
    stop,
)
from tests.graph import netns

pytestmark = pytest.mark.graph
two_hosts = netns.two_hosts  # the rig fixture
CELLS = ("cell_a", "cell_b")
# cell_a: only the frames detected in cross; cell_b: the stream; cell_c (its executive on the compute box): neither
SENDS_FRAMES = {"cell_a": True, "cell_b": False, "cell_c": False}
LEASE = 0.3  # s: the sim bridge's client_lease (sim_bridge.yaml)
CAMERA_RATE = 2.0  # Hz of each sim camera
FRAME_MB = (640 * 480 * 3 + 640 * 480 * 2) / MB  # one 640x480 RGB + 16UC1 depth frame
SKILL = "test-skill"  # the stand-ins' skill
STANDINS = [sys.executable, "-m", "tests.kalm_cell.executive.standins"]
DELAY = 1.5  # s each stand-in answer waits: the link is cut inside the policy's stage
NAMED_WITHIN = 15.0  # s from the cut to a failure naming a compute-box node: 5 s DDS lease (scripts/fastdds.xml)
# long stage limits: only the lost link, not a time limit, may end a wait within NAMED_WITHIN
EXECUTIVE = ["-p", "candidates:=4", "-p", "service_wait:=30.0", "-p", "detect_timeout:=30.0",
             "-p", "sample_timeout:=30.0", "-p", "feasibility_timeout:=30.0"]
COMPUTE_NODES = {"standin_perception", "standin_policy", "kalm_planner", "kalm_perception"}


def cell_processes(cell: str) -> tuple[dict[str, list[str]], dict[str, list[str]]]:
    """(robot PC, compute box) commands of one cell, from the two hosts' launch files."""
    sends = SENDS_FRAMES[cell]
    robot = robot_pc(cell, camera_rate=CAMERA_RATE, send_frames=sends)
    robot["kalm_executive"] += EXECUTIVE
    launched = compute_box(cell, skill_dir="", camera_subscription=not sends)
    perception = launched["kalm_perception"]
    at = perception.index("skill_dir:=")
    perception = perception[:at - 1] + perception[at + 1:]  # no skill: it only reads the camera
    ns = ["-r", f"__ns:=/{cell}"]
    compute = {
        "kalm_perception": [*perception, "-r", "kalm/detect_keypoints:=kalm/detect_keypoints_unused"],
        "standin_perception": [*STANDINS, "perception", "--ros-args", *ns, "-p", f"delay:={DELAY}",
                               "-p", f"require_frame:={str(sends).lower()}"],
        "standin_policy": [*STANDINS, "policy", "--ros-args", *ns, "-p", f"delay:={DELAY}"],
        "kalm_planner": [*launched["kalm_planner"], "-p", "request_time_limit:=5.0"],
    }
    return robot, compute


@pytest.fixture(scope="module")
def cells(two_hosts):
    rig = two_hosts
    started = {}
    for cell in CELLS:
        robot, compute = cell_processes(cell)
        started.update({f"{cell}/{name}": rig.start(rig.robot, cmd) for name, cmd in robot.items()})
        started.update({f"{cell}/{name}": rig.start(rig.compute, cmd) for name, cmd in compute.items()})
    yield rig
    for name, process in started.items():
        output = stop(process)
        assert process.returncode in (0, -9), f"{name} exited {process.returncode}:\n{output[-3000:]}"


@pytest.fixture(scope="module")
def commander_across(cells):
    """cell_c: its executive on the compute box, across the link from the bridge it commands (not what the launch
    files do: what a lost link then does to a motion)."""
    rig = cells
    robot, compute = cell_processes("cell_c")
    executive = robot.pop("kalm_executive")
    compute = {name: cmd for name, cmd in compute.items() if name != "kalm_perception"}
    started = {"sim_bridge": rig.start(rig.robot, robot["sim_bridge"]),
               **{name: rig.start(rig.compute, cmd) for name, cmd in {**compute, "kalm_executive": executive}.items()}}
    yield rig
    for name, process in started.items():
        output = stop(process)
        assert process.returncode in (0, -9), f"cell_c/{name} exited {process.returncode}:\n{output[-3000:]}"


def client(rig, cell: str, seeds: list[int], timeout: float = 400.0, **options) -> list[dict]:
    records, output = run_in(rig, client_command(cell, SKILL, seeds, trial_timeout=180, graph_wait=240,
                                                 **options), timeout)
    assert any(r["event"] == "ready" for r in records), output[-3000:]
    return records


def events(records: list[dict], kind: str) -> list[dict]:
    return [r for r in records if r["event"] == kind]


def test_a_rig_that_cannot_be_made_fails_the_test_naming_why(tmp_path, monkeypatch):
    fake_ip = tmp_path / "ip"  # what `ip netns add` says to a user who is not root
    fake_ip.write_text("#!/bin/sh\necho 'mount --make-shared /run/netns failed: Operation not permitted' >&2\n"
                       "exit 1\n")
    fake_ip.chmod(0o755)
    monkeypatch.setenv("PATH", f"{tmp_path}:{os.environ['PATH']}")
    with pytest.raises(pytest.fail.Exception) as failed:
        netns.make_rig(1)
    assert "cannot make the two-host rig" in str(failed.value) and "Operation not permitted" in str(failed.value)


def test_a_rig_left_by_a_killed_run_is_removed_and_a_live_ones_kept():
    dead = subprocess.Popen(["true"])
    dead.wait()
    names = [f"{PREFIX}-{dead.pid}-robot", f"{PREFIX}-{os.getpid()}-kept"]
    for name in names:
        ip("netns", "add", name)
    try:
        assert names[0] in remove_leftovers()
        listed = ip("netns", "list").stdout
        assert names[0] not in listed and names[1] in listed
    finally:
        ip("netns", "del", names[1], check=False)
        ip("netns", "del", names[0], check=False)


def sent_mb(rig, seconds: float) -> float:
    """MB robot -> compute box over `seconds` with no trial running: the camera streams that cross the link."""
    _, sent = rig.counters()
    time.sleep(seconds)
    return (rig.counters()[1] - sent) / MB


def test_a_trial_runs_across_the_hosts_with_its_frame_in_the_request(cells):
    rig = cells
    received, sent = rig.counters()
    records = client(rig, "cell_a", [3], count_veth=rig.robot.veth)  # waits for both hosts' nodes
    received_after, sent_after = rig.counters()
    [trial] = events(records, "trial")
    # what the same stand-in skill gives on one host (test_trial_reasons.py): it ran to its end, the drawer is shut;
    # the stand-in answered, so the detect request carried a frame
    assert trial["executive_success"] and not trial["success"], trial
    assert trial["reason"].startswith("task not achieved: drawer opening "), trial
    idle_mb_per_s = sent_mb(rig, 6.0) / 6.0  # cell_b's stream (its perception reads across the link); cell_a: none
    stream_mb_per_s = CAMERA_RATE * FRAME_MB
    assert idle_mb_per_s > 0.5 * stream_mb_per_s, \
        f"{idle_mb_per_s:.2f} MB/s: cell_b's camera stream ({stream_mb_per_s:.1f} MB/s) did not cross the link"
    # What cell_a's trial moved across beside cell_b's stream: its frame detected in and the depth sent on to the
    # planner (about 2.2 MB), times the UDP resends of their 64 KB fragments, which vary with the load (3-17 MB
    # seen): printed, not asserted. That cell_a's camera stream does not cross, the graph shows: no reader of it on
    # the compute box (test_two_cells_run_at_once_without_cross_talk); that its frame did, the stand-in's answer.
    extra = trial["sent_bytes"] / MB - idle_mb_per_s * trial["seconds"]
    print(f"\nacross the veth during one cell_a trial ({trial['seconds']:.1f} s): robot -> compute "
          f"{trial['sent_bytes'] / MB:.1f} MB ({extra:+.1f} MB beside cell_b's {idle_mb_per_s:.2f} MB/s stream; one "
          f"frame is {FRAME_MB:.2f} MB); the client's whole life: robot -> compute {(sent_after - sent) / MB:.1f} MB, "
          f"compute -> robot {(received_after - received) / MB:.2f} MB")
    assert (received_after - received) / MB > 0.01, "the answers did not cross the link"


def test_link_loss_mid_trial_is_named_fast_and_the_next_trial_runs(cells):
    rig = cells
    records = client(rig, "cell_a", [4], cut_link=rig.robot.veth, cut_at="sample")
    assert events(records, "link_down"), records
    assert len(events(records, "failure")) == 1, records
    [failure] = events(records, "failure")
    print(f"\nlink cut during sample: named after {failure['after']:.2f} s: {failure['error']}")
    assert "left the graph" in failure["error"], failure
    assert failure["node"].rsplit("/", 1)[-1] in COMPUTE_NODES and failure["node"].startswith("/cell_a/"), failure
    assert failure["after"] < NAMED_WITHIN, failure
    [back] = events(records, "link_up")
    assert back["back"], "the compute box's services did not come back after the link did"
    # a new client process: after the leases ran out, the endpoints match again when the link is back, but a
    # participant that dropped the compute box never gets its node names again (docs/robot.md, "Two PCs"), and
    # CellClient's graph watch finds servers by node name
    [trial] = events(client(rig, "cell_a", [5]), "trial")
    assert trial["executive_success"], trial


def test_link_loss_under_a_commander_across_the_link_stops_the_arm(commander_across):
    """The executive on the other host from its bridge: the link goes down during the approach; the bridge brings
    the arm to rest within its lease (the heartbeats stop coming) and the client names a node across the link
    gone."""
    rig = commander_across
    records = client(rig, "cell_c", [8], cut_link=rig.robot.veth, cut_at="approach", bridge_wait=1.0,
                     camera_wait=0)
    assert events(records, "link_down"), records
    [failure] = events(records, "failure")
    # every compute-box node's DDS lease runs out at once: the client names the first it finds gone
    assert "left the graph" in failure["error"], failure
    assert failure["node"] in {f"/cell_c/{n}" for n in (*COMPUTE_NODES, "kalm_executive")}, failure
    assert failure["after"] < NAMED_WITHIN, failure
    [goals] = events(records, "bridge_goals")
    print(f"\nlink cut during the approach: the bridge's goal ended {goals['ended']} (s after the cut); the "
          f"client named {failure['node']} gone after {failure['after']:.2f} s")
    assert goals["ended"], "the bridge's goal did not end after its commander's link went down"
    how, after = goals["ended"][0]
    assert how == "aborted" and after < LEASE + 1.5, goals
    [back] = events(records, "link_up")
    assert back["back"], "the compute box's services did not come back after the link did"


def test_two_cells_run_at_once_without_cross_talk(cells):
    rig = cells
    commands = {cell: rig.command(rig.robot, client_command(cell, SKILL, [seed], trial_timeout=180, graph_wait=240,
                                                            watch=list(CELLS)))
                for cell, seed in zip(CELLS, (6, 7), strict=True)}
    running = {cell: subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
               for cell, cmd in commands.items()}
    try:
        outputs = {cell: process.communicate(timeout=400)[0] for cell, process in running.items()}
    finally:
        for process in running.values():
            stop(process)
    reports = {}
    for cell, output in outputs.items():
        records = client_records(output)
        [trial] = events(records, "trial")
        assert trial["executive_success"], f"{cell}: {trial}"
        [reports[cell]] = events(records, "watch")
    report = reports["cell_a"]  # the graph as one client saw it; its own heartbeats and goals, and the other's
    for cell in CELLS:
        other = next(c for c in CELLS if c != cell)
        assert report["heartbeat_publishers"][cell] == [f"/{cell}/kalm_executive"], report
        beats, goals = set(report["heartbeats"][cell]), set(report["goals"][cell])
        assert beats and beats <= goals, f"{cell}: its executive's goals did not all reach its bridge: {report}"
        assert not beats & set(report["goals"][other]), f"a goal of {cell}'s executive reached {other}'s bridge"
        readers, writers = report["camera_readers"][cell], report["camera_writers"][cell]
        reader = "kalm_executive_sensors" if SENDS_FRAMES[cell] else "kalm_perception_sensors"
        assert readers == [f"/{cell}/{reader}"], f"{cell}'s camera readers: {readers}; {report}"
        assert writers and all(w.startswith(f"/{cell}/sim_bridge") for w in writers), writers
