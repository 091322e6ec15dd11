"""Stop latency: how soon a bridge stops a motion whose commander is gone (kalm_cell.bridge_common's lease).

    python -m benchmarks.stop_latency [--repetitions 5] [--part sim|franka|all]

sim:    the kalm_sim_bridge (real time) runs a slow trajectory sent by a client process, which is then killed
        (SIGKILL): seconds from the kill to the first /joint_states with every arm joint at rest (< REST rad/s).
franka: the kalm_franka_bridge (armed) against the fake franka_ros2 (tests/kalm_cell/franka/fake_franka.py);
        seconds from the client's SIGKILL, and from the bridge's own SIGINT and SIGTERM, to the cancel request
        reaching FollowJointTrajectory (the fake records its wall-clock arrival).
healthy: motions whose client stays alive (camera at 30 Hz, `--load N` busy processes beside): how many run to
        their end; a lease that stops a live client's motion shows here.
Prints median and max per case and the load average. The graph tests (tests/graph/test_liveness.py) run one
repetition of each with generous bounds. Run from the repository root with scripts/env.sh sourced (and, for
franka, KALM_EXTRA_WORKSPACES=$PWD/tests/fake_franka_ws/install).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from kalm_runtime.node_runtime import wait_for

ROOT = Path(__file__).resolve().parents[1]
NODE_BIN = ROOT / "ros2_ws" / "install" / "kalm_bringup" / "lib" / "kalm_bringup"
ACTION = "/kalm/execute_trajectory"
REST = 0.01  # rad/s: every arm joint slower than this is at rest
MOVING = 0.05  # rad/s: the arm is under way
SIM_BRIDGE = [str(NODE_BIN / "kalm_sim_bridge"), "--ros-args", "-p", "real_time:=true", "-p", "camera_rate:=2.0"]
FRANKA_BRIDGE = [str(NODE_BIN / "kalm_franka_bridge"), "--ros-args", "-p", "armed:=true"]


def start(cmd: list[str], domain: int) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1", ROS_DOMAIN_ID=str(domain))
    return subprocess.Popen([str(c) for c in cmd], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env)


def stop(process: subprocess.Popen, sig: int = signal.SIGINT, timeout: float = 15.0) -> str:
    """Signal, wait, kill if needed; everything the process printed."""
    if process.poll() is None:
        process.send_signal(sig)
    try:
        return process.communicate(timeout=timeout)[0]
    except subprocess.TimeoutExpired:
        process.kill()
        return process.communicate()[0]


@contextlib.contextmanager
def processes(domain: int, **commands: list[str]) -> Iterator[dict[str, subprocess.Popen]]:
    """Started processes by name; on exit each still running is stopped with SIGINT (and must exit 0)."""
    started = {name: start(cmd, domain) for name, cmd in commands.items()}
    try:
        yield started
    finally:
        outputs = {name: stop(p) for name, p in started.items() if p.returncode is None}
        for name, output in outputs.items():
            if started[name].returncode != 0:
                raise RuntimeError(f"{name} exited {started[name].returncode}:\n{output[-4000:]}")


class Observer:
    """An rclpy node in this process: the arm's /joint_states as (receive time, positions, velocities)."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import JointState

        from kalm_runtime.node_runtime import SpinThread

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node("stop_latency_observer", context=self.context)
        self.states: list[tuple[float, np.ndarray, np.ndarray]] = []
        self._lock = threading.Lock()
        self.node.create_subscription(JointState, "/joint_states", self._on_state, 50)
        executor = SingleThreadedExecutor(context=self.context)
        executor.add_node(self.node)
        self._spinner = SpinThread(executor, "stop-latency-spin").start()

    def _on_state(self, msg) -> None:
        velocity = np.asarray(msg.velocity[:7], dtype=float) if len(msg.velocity) >= 7 else np.zeros(7)
        with self._lock:
            self.states.append((time.monotonic(), np.asarray(msg.position[:7], dtype=float), velocity))

    def latest(self, timeout: float = 30.0) -> tuple[float, np.ndarray, np.ndarray]:
        if not wait_for(lambda: self.states, timeout, period=0.02):
            raise RuntimeError(f"no /joint_states within {timeout} s")
        with self._lock:
            return self.states[-1]

    def at_rest_since(self, since: float, hold: float = 0.2, timeout: float = 10.0) -> float:
        """Seconds from `since` (time.monotonic) to the first state at rest that stays at rest for `hold` s."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                states = [s for s in self.states if s[0] >= since]
            rest_from = None  # receive time of the first state of the current run at rest
            for stamp, _, velocity in states:
                rest_from = (rest_from or stamp) if np.abs(velocity).max() < REST else None
                if rest_from is not None and stamp >= rest_from + hold:
                    return rest_from - since
            time.sleep(0.05)
        raise RuntimeError(f"the arm was not at rest within {timeout} s")

    def close(self) -> None:
        import rclpy

        self._spinner.stop()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def client_command(joint: int, delta: float, duration: float) -> list[str]:
    """A client process that moves `joint` by `delta` rad over `duration` s and prints EXECUTING once the bridge
    took the goal; it then waits to be killed."""
    return [sys.executable, "-m", "benchmarks.stop_latency", "--client", str(joint), str(delta), str(duration)]


def run_client(joint: int, delta: float, duration: float) -> int:
    """The client process (see client_command): heartbeats through kalm_runtime.action_client, as the executive."""
    import rclpy
    from sensor_msgs.msg import JointState

    from kalm_msgs.action import ExecuteTrajectory
    from kalm_msgs_py.trajectory import data_to_joint_trajectory, make_trajectory
    from kalm_planner.description import FR3_JOINT_NAMES
    from kalm_runtime.action_client import ActionClient
    from kalm_runtime.node_runtime import SpinThread

    rclpy.init()
    node = rclpy.create_node("stop_latency_client")
    states: list = []
    node.create_subscription(JointState, "/joint_states", states.append, 10)
    client = ActionClient(node, ExecuteTrajectory, ACTION, heartbeat=True)
    executor = rclpy.executors.MultiThreadedExecutor(num_threads=2)
    executor.add_node(node)
    SpinThread(executor).start()
    if not client.wait_for_server(timeout_sec=60) or not wait_for(lambda: states, 60, period=0.02):
        print("no bridge", flush=True)
        return 1
    index = {n: i for i, n in enumerate(states[-1].name)}
    start = np.array([states[-1].position[index[n]] for n in FR3_JOINT_NAMES])
    shape = 0.5 - 0.5 * np.cos(np.linspace(0, np.pi, 61))
    offsets = np.zeros(7)
    offsets[joint] = delta
    trajectory = make_trajectory(FR3_JOINT_NAMES, start + np.outer(shape, offsets), np.linspace(0, duration, 61))
    handle = client.send_goal_and_wait(ExecuteTrajectory.Goal(trajectory=data_to_joint_trajectory(trajectory)), 30)
    print("EXECUTING" if handle is not None else "REJECTED", flush=True)
    result = handle.get_result_async() if handle is not None else None
    wait_for(lambda: result is not None and result.done(), duration + 30, period=0.02)  # killed long before, normally
    answer = result.result().result if result is not None and result.done() else None
    print(f"RESULT {'succeeded' if answer is not None and answer.success else 'failed'}: "
          f"{answer.message if answer is not None else 'no result'}", flush=True)
    return 0


def await_line(process: subprocess.Popen, text: str, timeout: float = 90.0) -> None:
    """Read the process's output until a line starts with `text` (in a thread: readline blocks)."""
    found = threading.Event()
    seen: list[str] = []

    def read() -> None:
        for line in process.stdout:
            seen.append(line)
            if line.startswith(text):
                found.set()
                return

    threading.Thread(target=read, daemon=True).start()
    if not found.wait(timeout):
        raise RuntimeError(f"no '{text}' from the client within {timeout} s:\n{''.join(seen)[-3000:]}")


def sim_client_kill(observer: Observer, domain: int, direction: float) -> float:
    """One repetition against a running sim bridge: s from the client's SIGKILL to the arm at rest."""
    client = start(client_command(0, 0.6 * direction, 6.0), domain)
    try:
        await_line(client, "EXECUTING")
        if not wait_for(lambda: np.abs(observer.latest()[2]).max() > MOVING, 10, period=0.02):
            raise RuntimeError("the arm never got under way")
        killed = time.monotonic()
        client.kill()
        return observer.at_rest_since(killed)
    finally:
        stop(client, signal.SIGKILL)


def sim_bench(domain: int, repetitions: int) -> list[float]:
    with processes(domain, bridge=SIM_BRIDGE):
        observer = Observer(domain)
        try:
            return [sim_client_kill(observer, domain, (-1) ** i) for i in range(repetitions)]
        finally:
            observer.close()


def busy_load(processes_wanted: int) -> list[subprocess.Popen]:
    """`processes_wanted` processes that each keep a core busy (Python loops), to load the machine."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(processes_wanted)]


def healthy_bench(domain: int, repetitions: int, load: int) -> tuple[int, list[str]]:
    """Motions whose client stays alive, with the camera at its default 30 Hz and `load` busy processes beside:
    how many ran to their end, and the messages of those that did not (a false stop says so)."""
    bridge = SIM_BRIDGE[:-2]  # without "-p camera_rate:=2.0": the default camera
    loaders = busy_load(load)
    failures: list[str] = []
    try:
        with processes(domain, bridge=bridge):
            for i in range(repetitions):
                client = start(client_command(i % 7, 0.2 * (-1) ** i, 3.0), domain)
                try:
                    output = client.communicate(timeout=120)[0]
                finally:
                    stop(client, signal.SIGKILL)
                line = next((ln for ln in output.splitlines() if ln.startswith("RESULT")), f"no result:\n{output}")
                if not line.startswith("RESULT succeeded"):
                    failures.append(line)
    finally:
        for loader in loaders:
            loader.kill()
            loader.wait()
    return repetitions - len(failures), failures


def records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line]


def franka_stop(record: Path, domain: int, direction: float, kill: subprocess.Popen | None = None,
                sig: int = signal.SIGKILL) -> float:
    """One repetition: a client sends a trajectory; once the fake controller has it, `kill` (the client when
    None) gets `sig`; s from that to the cancel request's arrival at the controller."""
    before = len(records(record))
    client = start(client_command(0, 0.3 * direction, 6.0), domain)
    try:
        await_line(client, "EXECUTING")
        if not wait_for(lambda: any(r["kind"] == "trajectory" for r in records(record)[before:]), 10, period=0.02):
            raise RuntimeError("the controller never got the trajectory")
        time.sleep(0.3)
        target = client if kill is None else kill
        sent = time.time()
        target.send_signal(sig)
        if not wait_for(lambda: any(r["kind"] == "cancel" for r in records(record)[before:]), 10, period=0.02):
            raise RuntimeError(f"no cancel reached the controller within 10 s of signal {sig}")
        return next(r["t"] for r in records(record)[before:] if r["kind"] == "cancel") - sent
    finally:
        stop(client, signal.SIGKILL)


def fake_franka(record: Path) -> list[str]:
    return [sys.executable, "-m", "tests.kalm_cell.franka.fake_franka", str(record)]


def franka_bench(domain: int, repetitions: int, folder: Path) -> dict[str, list[float]]:
    record = folder / "fake_franka.jsonl"
    record.touch()
    figures: dict[str, list[float]] = {"client SIGKILL": [], "bridge SIGINT": [], "bridge SIGTERM": []}
    with processes(domain, fake=fake_franka(record)):
        with processes(domain, bridge=FRANKA_BRIDGE):
            for i in range(repetitions):
                figures["client SIGKILL"].append(franka_stop(record, domain, (-1) ** i))
        for name, sig in (("bridge SIGINT", signal.SIGINT), ("bridge SIGTERM", signal.SIGTERM)):
            for i in range(repetitions):
                figures[name].append(franka_bridge_signal(record, domain, sig, (-1) ** i))
    return figures


def franka_bridge_signal(record: Path, domain: int, sig: int, direction: float) -> float:
    """One repetition with a bridge of its own, stopped by `sig` mid-motion: s to the cancel's arrival. The
    bridge must exit 0."""
    bridge = start(FRANKA_BRIDGE, domain)
    try:
        return franka_stop(record, domain, direction, kill=bridge, sig=sig)
    finally:
        with contextlib.suppress(subprocess.TimeoutExpired):
            bridge.wait(timeout=15.0)  # its own shutdown: a second signal meanwhile would cut it short
        output = stop(bridge)
        if bridge.returncode != 0:
            raise RuntimeError(f"the bridge exited {bridge.returncode} on signal {sig}:\n{output[-4000:]}")


def report(name: str, values: list[float]) -> None:
    print(f"{name:<28} median {statistics.median(values):.3f} s  max {max(values):.3f} s  "
          f"({len(values)} runs: {', '.join(f'{v:.3f}' for v in values)})")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repetitions", type=int, default=5)
    parser.add_argument("--part", choices=("sim", "franka", "healthy", "all"), default="all")
    parser.add_argument("--load", type=int, default=0, help="busy processes beside the healthy motions")
    parser.add_argument("--domain", type=int, default=int(os.environ.get("ROS_DOMAIN_ID", "0")) % 100 + 101)
    parser.add_argument("--client", nargs=3, type=float, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.client is not None:
        return run_client(int(args.client[0]), args.client[1], args.client[2])
    print(f"load average before: {os.getloadavg()}")
    if args.part in ("sim", "all"):
        report("sim: client SIGKILL -> rest", sim_bench(args.domain, args.repetitions))
    if args.part in ("franka", "all"):
        import tempfile

        with tempfile.TemporaryDirectory() as folder:
            for name, values in franka_bench(args.domain, args.repetitions, Path(folder)).items():
                report(f"franka: {name} -> cancel", values)
    if args.part in ("healthy", "all"):
        finished, failures = healthy_bench(args.domain, args.repetitions, args.load)
        print(f"healthy motions beside {args.load} busy processes: {finished}/{args.repetitions} ran to their end")
        for failure in failures:
            print(f"  {failure}")
    print(f"load average after: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
