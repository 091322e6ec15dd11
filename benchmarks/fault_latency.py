"""Fault latency: seconds from a node's SIGKILL to `kalm_cell.graph_watch` naming it as gone (what `kalm run
--no-launch` and the executive wait on before they stop naming the node).

    python -m benchmarks.fault_latency [--nodes kalm_planner,kalm_executive] [--repeats 3] [--fastdds-default]

Each node executable runs alone in its own process in a fresh DDS domain and is SIGKILLed once it serves; a probe
node in this process polls the graph every 0.1 s. --fastdds-default runs the nodes without scripts/fastdds.xml
(Fast DDS's 20 s participant lease) for comparison. The whole cell under faults: tests/graph/test_faults.py -s.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NODE_BIN = ROOT / "ros2_ws" / "install" / "kalm_bringup" / "lib" / "kalm_bringup"
SERVES = {"kalm_planner": ("/kalm/check_feasibility", False), "kalm_executive": ("/kalm/run_skill", True),
          "kalm_perception": ("/kalm/detect_keypoints", False)}


def measure(executable: str, domain: int, default_lease: bool, timeout: float = 60.0) -> float:
    """Seconds from SIGKILL to the graph watch's answer for one run of `executable`."""
    import rclpy

    from kalm_cell.graph_watch import GraphWatch
    from kalm_runtime.node_runtime import SpinThread

    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    if default_lease:
        env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
    process = subprocess.Popen([str(NODE_BIN / executable)], env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node("fault_latency_probe", context=context)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = SpinThread(executor).start()
    try:
        watch, (name, action) = GraphWatch(node), SERVES[executable]
        deadline = time.monotonic() + timeout
        while (server := watch.server(name, action)) is None:
            if time.monotonic() > deadline or process.poll() is not None:
                raise RuntimeError(f"{executable} did not come up (exit {process.poll()})")
            time.sleep(0.1)
        process.send_signal(signal.SIGKILL)
        killed = time.monotonic()
        while watch.gone(server) is None:
            if time.monotonic() - killed > timeout:
                raise RuntimeError(f"{executable}: still on the graph {timeout:.0f} s after SIGKILL")
            time.sleep(0.1)
        return time.monotonic() - killed
    finally:
        process.kill()
        process.wait()
        spinner.stop()
        node.destroy_node()
        rclpy.shutdown(context=context)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", default="kalm_planner,kalm_executive", help="node executables, comma-separated")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--fastdds-default", action="store_true", help="without scripts/fastdds.xml (20 s lease)")
    args = parser.parse_args(argv)
    domain = 90 + os.getpid() % 10
    lease = "Fast DDS default lease" if args.fastdds_default else os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE", "?")
    print(f"profile: {lease}; load: {os.getloadavg()[0]:.1f}")
    for executable in args.nodes.split(","):
        seconds = [measure(executable, domain, args.fastdds_default) for _ in range(args.repeats)]
        print(f"{executable}: SIGKILL -> named gone in median {statistics.median(seconds):.2f} s "
              f"(min {min(seconds):.2f}, max {max(seconds):.2f}, n={len(seconds)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
