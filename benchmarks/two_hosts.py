"""Two hosts, one cell: the robot PC (sim bridge, executive) and the compute box (perception, policy, planner,
distill) in two network namespaces joined by a veth pair; DDS crosses it over UDP only. Needs root.

    python -m benchmarks.two_hosts SKILL_DIR [--trials 20] [--first-seed 1000] [--traffic-seconds 20] [--out F.json]
    python -m benchmarks.two_hosts SKILL_DIR --stream ...     (perception reads the camera stream across the link)
    python -m benchmarks.two_hosts SKILL_DIR --one-host ...   (the baseline: every node in one namespace)

Figures: the success of `--trials` trials run across the hosts (camera at `kalm run`'s trial rate) and the bytes
that crossed robot -> compute box during them, the seconds from cutting the link (`ip link set ... down`, during
the policy's stage) to the trial's named failure, then one more trial once the link is back, and the traffic
across the veth with no trial running, the bridge started again at `--traffic-rate` (30 Hz 640x480 RGBD). By
default the executive sends the frame to detect in with each request (the two-PC launch files' default: only the
frames detected in cross the link); `--stream` has perception read the camera across the link instead.
`--one-host` runs the same trials, the same client, with both hosts' nodes in the robot namespace (loopback only).

The same module holds the rig (`TwoHosts`) that tests/graph/netns.py wraps as a fixture, and the trial client
started inside the robot namespace (`python -m benchmarks.two_hosts client ...`, JSON lines on stdout).
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from kalm_runtime.processes import stop_process

ROOT = Path(__file__).resolve().parents[1]
PREFIX = "kalm2h"  # namespace names: kalm2h-<pid of the creating process>-<host>
SUBNETS = ipaddress.ip_network("10.231.0.0/16")  # one /30 per rig, clear of this host's own addresses
# Fast DDS would carry the traffic of two namespaces of one host through /dev/shm, past the veth: UDP only.
RIG_ENVIRONMENT = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4",
                   "PYTHONUNBUFFERED": "1"}
MB = 1e6


class RigError(RuntimeError):
    """The namespaces or the link could not be made; the message has `ip`'s reason."""


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    done = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and done.returncode != 0:
        raise RigError(f"ip {' '.join(args)}: {done.stderr.strip() or done.returncode}")
    return done


@dataclass(frozen=True)
class Host:
    namespace: str  # network namespace
    veth: str  # its end of the pair
    address: str  # with prefix length, e.g. 10.231.4.1/30


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_leftovers() -> list[str]:
    """Namespaces of rigs whose creating process is gone (a crashed or killed run), with what runs in them."""
    removed = []
    for line in ip("netns", "list").stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        parts = name.split("-")
        if len(parts) == 3 and parts[0] == PREFIX and parts[1].isdigit() and not _pid_alive(int(parts[1])):
            _remove_namespace(name)
            removed.append(name)
    return removed


def _remove_namespace(name: str) -> None:
    """Stop what still runs in `name` (the rig's own children), then delete it (its veth end goes with it)."""
    pids = [int(p) for p in ip("netns", "pids", name, check=False).stdout.split()]
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    ip("netns", "del", name, check=False)


def free_subnet() -> ipaddress.IPv4Network:
    """A /30 of SUBNETS that no interface of this host (nor a leftover rig) uses, keyed by this process."""
    used = [ipaddress.ip_interface(word).network for line in ip("-4", "-o", "addr").stdout.splitlines()
            for word in line.split() if "/" in word and word[0].isdigit()]
    candidates = list(SUBNETS.subnets(new_prefix=30))
    start = os.getpid() % len(candidates)
    for offset in range(len(candidates)):
        subnet = candidates[(start + offset) % len(candidates)]
        if not any(subnet.overlaps(other) for other in used):
            return subnet
    raise RigError(f"no free /30 in {SUBNETS}")


class TwoHosts:
    """Two network namespaces, `robot` and `compute`, joined by a veth pair with addresses of their own.
    `create()` first removes leftovers of crashed runs; `remove()` stops every process started here and deletes
    both namespaces (call it in a `finally`)."""

    def __init__(self, domain: int) -> None:
        self.domain = domain
        tag = f"{PREFIX}-{os.getpid()}"
        subnet = free_subnet()
        first, second = (f"{address}/30" for address in list(subnet.hosts())[:2])
        self.robot = Host(f"{tag}-robot", f"{PREFIX}{os.getpid() % 100000}r", first)
        self.compute = Host(f"{tag}-compute", f"{PREFIX}{os.getpid() % 100000}c", second)
        self.processes: list[subprocess.Popen] = []

    def create(self) -> TwoHosts:
        remove_leftovers()
        try:
            for host in (self.robot, self.compute):
                ip("netns", "add", host.namespace)
            ip("link", "add", self.robot.veth, "type", "veth", "peer", "name", self.compute.veth)
            for host in (self.robot, self.compute):
                ip("link", "set", host.veth, "netns", host.namespace)
                ip("-n", host.namespace, "addr", "add", host.address, "dev", host.veth)
                ip("-n", host.namespace, "link", "set", "lo", "up")
                ip("-n", host.namespace, "link", "set", host.veth, "up")
        except BaseException:
            self.remove()
            raise
        return self

    def remove(self) -> None:
        for process in self.processes:
            stop(process)
        for host in (self.robot, self.compute):
            _remove_namespace(host.namespace)
        ip("link", "del", self.robot.veth, check=False)  # created but not yet moved into a namespace

    def environment(self) -> dict[str, str]:
        """What every process of the rig gets on top of this one's environment (tests/conftest.py sets LOCALHOST
        discovery, which would never cross the link)."""
        return {**RIG_ENVIRONMENT, "ROS_DOMAIN_ID": str(self.domain)}

    def command(self, host: Host, cmd: list) -> list[str]:
        """`cmd` run inside `host`'s namespace with the rig's environment."""
        assignments = [f"{name}={value}" for name, value in self.environment().items()]
        return ["ip", "netns", "exec", host.namespace, "env", *assignments, *(str(c) for c in cmd)]

    def start(self, host: Host, cmd: list) -> subprocess.Popen:
        """A process in `host`, its output (stdout and stderr) piped; stopped by `remove()` at the latest."""
        process = subprocess.Popen(self.command(host, cmd), cwd=ROOT, stdout=subprocess.PIPE,
                                   stderr=subprocess.STDOUT, text=True)
        self.processes.append(process)
        return process

    def set_link(self, up: bool, host: Host | None = None) -> None:
        host = host or self.robot
        ip("-n", host.namespace, "link", "set", host.veth, "up" if up else "down")

    def counters(self, host: Host | None = None) -> tuple[int, int]:
        """(received, sent) bytes of `host`'s veth end, read inside its namespace."""
        host = host or self.robot
        statistics = f"/sys/class/net/{host.veth}/statistics"
        done = subprocess.run(["ip", "netns", "exec", host.namespace, "cat", f"{statistics}/rx_bytes",
                               f"{statistics}/tx_bytes"], capture_output=True, text=True, timeout=30, check=True)
        received, sent = (int(v) for v in done.stdout.split())
        return received, sent


def stop(process: subprocess.Popen, timeout: float = 20.0) -> str:
    """SIGINT (what a user's Ctrl-C sends), SIGKILL after `timeout`; everything the process printed."""
    return stop_process(process, timeout)


# ---- the cell's processes, from the two hosts' launch files ----

def host_commands(launch: str, arguments: dict[str, str]) -> dict[str, list[str]]:
    from kalm_cell.launcher.description import package_share, parse_launch_file

    specs = parse_launch_file(package_share("kalm_bringup") / "launch" / launch, arguments)
    return {spec.name: [str(c) for c in spec.cmd] for spec in specs}


def robot_pc(namespace: str, camera_rate: float, send_frames: bool = True) -> dict[str, list[str]]:
    return host_commands("sim_robot_pc.launch.yaml", {"namespace": namespace, "camera_rate": str(camera_rate),
                                                      "send_frames": str(send_frames).lower()})


def compute_box(namespace: str, skill_dir: Path | str, camera_subscription: bool = False) -> dict[str, list[str]]:
    return host_commands("compute_box.launch.yaml", {"namespace": namespace, "skill_dir": str(skill_dir),
                                                     "camera_subscription": str(camera_subscription).lower()})


# ---- the trial client, run inside the robot namespace ----

REMOTE_SERVICES = ("kalm/detect_keypoints", "kalm/sample_trajectories", "kalm/check_feasibility")


def _emit(**record) -> None:
    print(json.dumps(record), flush=True)


def _uuid(message) -> str:
    return bytes(message.uuid).hex() if hasattr(message, "uuid") else bytes(message.goal_id.uuid).hex()


TERMINAL = {4: "succeeded", 5: "canceled", 6: "aborted"}  # action_msgs/GoalStatus


class GoalWatch:
    """Who drives which bridge and who reads which camera, as the graph shows it: the goal ids each cell's bridge
    reports (its action status) and when each ended how, the goal ids of the heartbeats sent to it and the nodes
    that send them, and the nodes on each end of each cell's colour and depth topics."""

    def __init__(self, node, namespaces: list[str]) -> None:
        from action_msgs.msg import GoalStatusArray
        from unique_identifier_msgs.msg import UUID

        from kalm_runtime import graph_names
        from kalm_runtime.action_client import HEARTBEAT_QOS, heartbeat_topic

        self.node = node
        self.goals: dict[str, set[str]] = {ns: set() for ns in namespaces}
        self.ended: dict[str, dict[str, tuple[str, float]]] = {ns: {} for ns in namespaces}  # id: (how, monotonic)
        self.heartbeats: dict[str, set[str]] = {ns: set() for ns in namespaces}
        self.beats = {ns: heartbeat_topic(f"/{ns}/{graph_names.EXECUTE_TRAJECTORY}") for ns in namespaces}
        self.cameras = {ns: [f"/{ns}/{graph_names.COLOR_IMAGE}", f"/{ns}/{graph_names.ALIGNED_DEPTH}"]
                        for ns in namespaces}
        for ns in namespaces:
            node.create_subscription(GoalStatusArray, f"/{ns}/{graph_names.EXECUTE_TRAJECTORY}/_action/status",
                                     lambda m, ns=ns: self._on_status(ns, m), 10)
            node.create_subscription(UUID, self.beats[ns], lambda m, ns=ns: self.heartbeats[ns].add(_uuid(m)),
                                     HEARTBEAT_QOS)

    def _on_status(self, ns: str, message) -> None:
        for status in message.status_list:
            goal = _uuid(status.goal_info)
            self.goals[ns].add(goal)
            if status.status in TERMINAL and goal not in self.ended[ns]:
                self.ended[ns][goal] = TERMINAL[status.status], time.monotonic()

    def ended_since(self, ns: str, since: float) -> list[tuple[str, float]]:
        """(how, seconds after `since`) of the goals of `ns`'s bridge that ended after `since` (monotonic)."""
        return sorted(((how, at - since) for how, at in self.ended[ns].values() if at > since), key=lambda e: e[1])

    def _nodes(self, infos) -> list[str]:
        return sorted({f"{i.node_namespace.rstrip('/')}/{i.node_name}" for i in infos})

    def report(self, discovery: float = 30.0) -> dict:
        """What the graph shows, once every cell's camera has a reader or after `discovery` s (a fresh client may
        still be discovering the other host's endpoints when its trial ends: discovery is not what this reports
        on)."""
        from kalm_runtime.node_runtime import wait_for

        get = self.node
        if discovery > 0:
            wait_for(lambda: all(get.count_subscribers(t) > 0 for ts in self.cameras.values() for t in ts), discovery)
        return {"goals": {ns: sorted(ids) for ns, ids in self.goals.items()},
                "heartbeats": {ns: sorted(ids) for ns, ids in self.heartbeats.items()},
                "heartbeat_publishers": {ns: self._nodes(get.get_publishers_info_by_topic(t))
                                         for ns, t in self.beats.items()},
                "camera_readers": {ns: self._nodes(i for t in ts for i in get.get_subscriptions_info_by_topic(t))
                                   for ns, ts in self.cameras.items()},
                "camera_writers": {ns: self._nodes(i for t in ts for i in get.get_publishers_info_by_topic(t))
                                   for ns, ts in self.cameras.items()}}


def wait_for_remote(client, timeout: float) -> bool:
    """Until the compute box's services are served again in the client's cell (after the link came back)."""
    from kalm_runtime.node_runtime import wait_for

    names = [client.name(name) for name in REMOTE_SERVICES]
    return wait_for(lambda: all(client.node.count_services(name) > 0 for name in names), timeout, period=0.2)


def _cutter(stage: str, veth: str, cut_at: list[float]):
    """A feedback callback that takes `veth` down once the trial reports `stage` started."""
    def on_feedback(feedback) -> None:
        if feedback.stage == stage and feedback.detail == "started" and not cut_at:
            time.sleep(0.3)  # inside the stage's wait
            ip("link", "set", veth, "down")
            cut_at.append(time.monotonic())
            _emit(event="link_down", stage=stage)

    return on_feedback


def _sent_bytes(veth: str) -> int:
    """Bytes `veth` (of this process's namespace) has sent; 0 without one."""
    return int(Path(f"/sys/class/net/{veth}/statistics/tx_bytes").read_text()) if veth else 0


def run_client(args: argparse.Namespace) -> int:
    from kalm_cell.cell_client import CellClient
    from kalm_runtime.errors import CliError

    with CellClient(f"two_hosts_cli_{os.getpid()}", namespace=args.namespace, views=False) as client:
        watch = GoalWatch(client.node, args.watch or [args.namespace])
        client.wait_for_graph(timeout=args.graph_wait)
        if not wait_for_remote(client, args.graph_wait):
            _emit(event="error", error=f"the compute box's services are not up in /{args.namespace}")
            return 1
        _emit(event="ready")
        for index, seed in enumerate(args.seeds):
            cut_at: list[float] = []
            cut = _cutter(args.cut_at, args.cut_link, cut_at) if args.cut_link and index == 0 else None
            try:
                client.reset(args.task, seed)
                sent = _sent_bytes(args.count_veth)
                record = client.run_trial(args.skill, seed, timeout=args.trial_timeout, on_feedback=cut)
                _emit(event="trial", seed=seed, success=record.success, executive_success=record.executive_success,
                      reason=record.reason, seconds=record.seconds, cut=bool(cut_at),
                      sent_bytes=_sent_bytes(args.count_veth) - sent)
            except CliError as error:  # NodeGone included: the named cause
                after = time.monotonic() - cut_at[0] if cut_at else None
                _emit(event="failure", seed=seed, error=str(error), node=getattr(error, "node", ""), after=after)
            if cut_at:  # this client's graph no longer names the compute box's nodes: the next trial needs a new one
                time.sleep(args.bridge_wait)  # a bridge whose commander is across the link ends its goal meanwhile
                _emit(event="bridge_goals", ended=watch.ended_since(args.namespace, cut_at[0]))
                ip("link", "set", args.cut_link, "up")
                _emit(event="link_up", back=wait_for_remote(client, args.graph_wait))
                break
        _emit(event="watch", **watch.report(args.camera_wait))
    return 0


def client_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--namespace", required=True, help="the cell's namespace")
    parser.add_argument("--skill", required=True, help="the skill's name, as the nodes know it")
    parser.add_argument("--task", default="drawer-open")
    parser.add_argument("--seeds", type=int, nargs="+", required=True)
    parser.add_argument("--cut-link", default="", help="veth to take down during the first trial")
    parser.add_argument("--cut-at", default="sample", help="the stage during which it goes down")
    parser.add_argument("--count-veth", default="", help="veth whose sent bytes each trial record carries")
    parser.add_argument("--watch", nargs="*", help="cells whose bridges' goals and heartbeats to record")
    parser.add_argument("--bridge-wait", type=float, default=0.0,
                        help="s to wait after a cut trial before reporting how the bridge's goals ended")
    parser.add_argument("--camera-wait", type=float, default=30.0,
                        help="s the final report waits for every watched camera to have a reader (0: none)")
    parser.add_argument("--graph-wait", type=float, default=120.0)
    parser.add_argument("--trial-timeout", type=float, default=300.0)


def client_command(namespace: str, skill: str, seeds: list[int], **options) -> list[str]:
    """`python -m benchmarks.two_hosts client ...` (options: cut_link, cut_at, watch, task, trial_timeout)."""
    command = [sys.executable, "-m", "benchmarks.two_hosts", "client", "--namespace", namespace, "--skill", skill,
               "--seeds", *map(str, seeds)]
    for name, value in options.items():
        values = value if isinstance(value, list | tuple) else [value]
        command += [f"--{name.replace('_', '-')}", *map(str, values)]
    return command


def client_records(output: str) -> list[dict]:
    """The client's JSON lines (the rest of its output is rclpy's logging)."""
    records = []
    for line in output.splitlines():
        if line.startswith("{"):
            with contextlib.suppress(json.JSONDecodeError):
                records.append(json.loads(line))
    return records


def run_in(rig: TwoHosts, command: list[str], timeout: float, trials: int = 0) -> tuple[list[dict], str]:
    """A client in the robot namespace, to its end; its records and its whole output. With `trials`, a progress
    bar of them on stderr."""
    from tqdm import tqdm

    process = subprocess.Popen(rig.command(rig.robot, command), cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    errors: list[str] = []
    reader = threading.Thread(target=lambda: errors.extend(process.stderr), daemon=True)
    reader.start()
    timer = threading.Timer(timeout, process.kill)
    timer.start()
    lines, done = [], 0
    with tqdm(total=trials, desc="trials", unit="trial", disable=not trials) as bar:
        for line in process.stdout:
            lines.append(line)
            record = client_records(line)
            if record and record[0]["event"] in ("trial", "failure"):
                done += bool(record[0].get("success"))
                bar.update(1)
                bar.set_postfix(success=f"{done}/{bar.n}")
    process.wait()
    timer.cancel()
    reader.join(timeout=5)
    stdout = "".join(lines)
    output = stdout + "".join(errors)
    if process.returncode != 0:
        why = f"killed after {timeout:.0f} s" if process.returncode == -9 else f"exited {process.returncode}"
        raise RuntimeError(f"the client {why}:\n{output[-3000:]}")
    return client_records(stdout), output


# ---- the benchmark ----

def traffic(rig: TwoHosts, seconds: float) -> float:
    """MB/s from the robot PC to the compute box over `seconds` (camera frames to perception, mostly)."""
    _, sent = rig.counters()
    time.sleep(seconds)
    _, sent_after = rig.counters()
    return (sent_after - sent) / seconds / MB


def trials(rig: TwoHosts, name: str, task: str, seeds: list[int]) -> dict:
    """The trials' success, and what crossed the link robot -> compute box during them (per trial and per s of
    trial: the camera frames, the stream or only those detected in)."""
    _, sent = rig.counters()
    records, _ = run_in(rig, client_command("cell", name, seeds, task=task, graph_wait=300),
                        timeout=len(seeds) * 400 + 300, trials=len(seeds))
    _, sent_after = rig.counters()
    done = [r for r in records if r["event"] in ("trial", "failure")]
    seconds = sum(r.get("seconds", 0.0) for r in done)
    mb = (sent_after - sent) / MB  # includes the client's start-up (discovery) and the resets between trials
    return {"trials": len(done), "successes": sum(bool(r.get("success")) for r in done),
            "failures": {r["seed"]: r.get("reason") or r.get("error") for r in done if not r.get("success")},
            "trial_seconds": seconds, "robot_to_compute_mb_per_trial": mb / max(len(done), 1),
            "robot_to_compute_mb_per_trial_second": mb / seconds if seconds else None}


def link_loss(rig: TwoHosts, name: str, task: str, seed: int) -> list[dict]:
    """A trial whose link is cut during the policy's stage, then (a new client, see docs/robot.md) the next one."""
    cut, _ = run_in(rig, client_command("cell", name, [seed], task=task, cut_link=rig.robot.veth, cut_at="sample"),
                    timeout=900)
    cut += run_in(rig, client_command("cell", name, [seed + 1], task=task), timeout=900)[0]
    return [r for r in cut if r["event"] in ("trial", "failure", "link_up")]


def measure(args: argparse.Namespace, rig: TwoHosts) -> dict:
    """Trials at the trial camera rate (`kalm run`'s), the link loss, then the traffic at `--traffic-rate` (the
    bridge started again at that rate) with no trial running."""
    from kalm_cell.run_cli import TRIAL_CAMERA_RATE, skill_identity

    name, task = skill_identity(args.skill_dir, None)
    compute = rig.robot if args.one_host else rig.compute
    send_frames = not args.stream
    robot = robot_pc("cell", TRIAL_CAMERA_RATE, send_frames=send_frames)
    bridge = rig.start(rig.robot, robot.pop("sim_bridge"))
    for cmd in robot.values():
        rig.start(rig.robot, cmd)
    for cmd in compute_box("cell", args.skill_dir.resolve(), camera_subscription=args.stream).values():
        rig.start(compute, cmd)
    seeds = list(range(args.first_seed, args.first_seed + args.trials))
    figures = {"skill": str(args.skill_dir), "task": task, "hosts": 1 if args.one_host else 2,
               "frames": "stream" if args.stream else "sent with each detect request",
               "trial_camera_rate_hz": TRIAL_CAMERA_RATE, **trials(rig, name, task, seeds)}
    if args.one_host:
        return figures
    figures["link_loss"] = link_loss(rig, name, task, seeds[-1] + 1)
    stop(bridge)
    rig.start(rig.robot, robot_pc("cell", args.traffic_rate, send_frames=send_frames)["sim_bridge"])
    time.sleep(args.traffic_seconds)  # the bridge's start-up, perception matching it again
    figures["traffic_rate_hz"] = args.traffic_rate
    figures["camera_mb_per_s"] = traffic(rig, args.traffic_seconds)
    return figures


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["client"]:
        parser = argparse.ArgumentParser(prog="python -m benchmarks.two_hosts client")
        client_arguments(parser)
        return run_client(parser.parse_args(argv[1:]))
    parser = argparse.ArgumentParser(prog="python -m benchmarks.two_hosts", description=__doc__.split("\n")[0])
    parser.add_argument("skill_dir", type=Path, help="a trained skill (kalm distill + kalm train, or make demo's)")
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=1000)
    parser.add_argument("--traffic-seconds", type=float, default=20.0)
    parser.add_argument("--traffic-rate", type=float, default=30.0,
                        help="Hz of the sim camera's 640x480 RGBD frames while the traffic is measured")
    parser.add_argument("--stream", action="store_true",
                        help="perception reads the camera stream across the link (camera_subscription:=true, "
                             "send_frames:=false) instead of the frames the executive sends with its requests")
    parser.add_argument("--one-host", action="store_true",
                        help="both hosts' nodes in one namespace (the same trials over loopback: the baseline)")
    parser.add_argument("--domain", type=int, default=42,
                        help="ROS domain (the namespaces see nothing but each other: any domain is quiet there)")
    parser.add_argument("--out", type=Path, help="write the figures as JSON here too")
    args = parser.parse_args(argv)
    rig = TwoHosts(args.domain).create()
    try:
        figures = measure(args, rig)
    finally:
        rig.remove()
    text = json.dumps(figures, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
