"""rclpy executor wake-ups for a 100 Hz /joint_states subscriber while the sim cell graph runs.

    python -m benchmarks.executor_wakeups SKILL_DIR [--task drawer-open] [--seconds 10]

Launches the sim cell graph (`kalm launch kalm_bringup sim_cell.launch.yaml`, real time, camera at 10 Hz), then
subscribes to /joint_states from a node of its own, once spun by a MultiThreadedExecutor (4 threads, as `run_node`
spins a node) and once by a SingleThreadedExecutor (as `run_node` spins a `sensor_node`), and counts the wait-set
wake-ups and the messages received. This is why high-rate subscriptions sit on a `sensor_node`.
"""

from __future__ import annotations

import argparse
import collections
import subprocess
import sys
import time
from pathlib import Path


def count_wakeups(executor_kind: str, seconds: float) -> tuple[int, int]:
    """(wait-set wake-ups, messages) of a /joint_states subscriber spun by the given executor kind."""
    import rclpy
    import rclpy.executors as executors
    from sensor_msgs.msg import JointState

    counts = collections.Counter()
    real = executors._rclpy

    class CountingWaitSet:
        def __init__(self, *args):
            self._wait_set = real.WaitSet(*args)

        def __getattr__(self, name):
            return getattr(self._wait_set, name)

        def wait(self, timeout):
            counts["wakeups"] += 1
            return self._wait_set.wait(timeout)

    class Module:
        def __getattr__(self, name):
            return CountingWaitSet if name == "WaitSet" else getattr(real, name)

    executors._rclpy = Module()
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node(f"wakeups_{executor_kind}", context=context)
        node.create_subscription(JointState, "/joint_states", lambda _msg: counts.update(["messages"]), 10)
        executor = (executors.MultiThreadedExecutor(num_threads=4, context=context) if executor_kind == "multi"
                    else executors.SingleThreadedExecutor(context=context))
        executor.add_node(node)
        time.sleep(1.0)  # discovery
        counts.clear()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.1)
        executor.shutdown()
        node.destroy_node()
    finally:
        executors._rclpy = real
        rclpy.shutdown(context=context)
    return counts["wakeups"], counts["messages"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("skill_dir", type=Path)
    parser.add_argument("--task", default="drawer-open")
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args(argv)
    graph = subprocess.Popen([sys.executable, "-m", "kalm_cell.cli", "launch", "kalm_bringup", "sim_cell.launch.yaml",
                              f"skill_dir:={args.skill_dir.resolve()}", f"task:={args.task}", "real_time:=true",
                              "camera_rate:=10.0"], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    try:
        print("waiting 20 s for the graph ...", flush=True)
        time.sleep(20.0)
        print("| executor | wake-ups / s | /joint_states messages / s (published at 100 Hz) |\n|---|---|---|")
        for kind in ("multi", "single"):
            wakeups, messages = count_wakeups(kind, args.seconds)
            print(f"| {kind} | {wakeups / args.seconds:.0f} | {messages / args.seconds:.0f} |", flush=True)
    finally:
        graph.terminate()
        graph.wait(timeout=30)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
