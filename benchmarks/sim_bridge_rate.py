"""Sim bridge rate: 640x480 RGBD frames per second while physics steps in real time (target 30 Hz on 2 cores).

    python -m benchmarks.sim_bridge_rate [--seconds 20] [--camera-rate 30] [--part core|graph|both]

core:  SimBridge.tick() + render, no ROS, as fast as possible: the frames per wall second the cell can produce
       at the given camera rate, and the real-time factor (simulation s per wall s).
graph: the kalm_sim_bridge node in its own process (real_time:=true), subscribed from this process: received
       colour, depth and joint-state rates, the real-time factor from /clock, and the CPU the bridge process and
       this reader used (set FASTDDS_BUILTIN_TRANSPORTS to compare Fast DDS's transports).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def core(seconds: float, camera_rate: float) -> None:
    from kalm_cell.sim.bridge import BridgeConfig, SimBridge

    bridge = SimBridge(BridgeConfig(camera_rate=camera_rate, real_time=False))
    frames, started, sim_start = 0, time.perf_counter(), bridge.cell.time
    while time.perf_counter() - started < seconds:
        frames += bridge.tick().scene_frame is not None
    wall = time.perf_counter() - started
    sim = bridge.cell.time - sim_start
    bridge.cell.close()
    print(f"core: {frames / wall:.1f} RGBD frames per wall second, real-time factor {sim / wall:.2f} "
          f"(camera {camera_rate} Hz of sim time; {frames} frames in {wall:.1f} s)")


def graph(seconds: float, camera_rate: float) -> None:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Image, JointState

    from kalm_runtime.qos import camera_qos

    node_process = subprocess.Popen(
        [sys.executable, "-c", "from kalm_cell.sim.bridge_node import main; main()", "--ros-args",
         "-p", "real_time:=true", "-p", f"camera_rate:={camera_rate}"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, env=dict(os.environ))
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("sim_bridge_rate", context=context)
    counts = {"color": 0, "depth": 0, "joints": 0}
    clock: list[tuple[float, float]] = []
    measuring = threading.Event()

    def count(name: str):
        return lambda _msg: counts.__setitem__(name, counts[name] + 1) if measuring.is_set() else None

    node.create_subscription(Image, "/camera/camera/color/image_raw", count("color"), camera_qos())
    node.create_subscription(Image, "/camera/camera/aligned_depth_to_color/image_raw", count("depth"),
                             camera_qos())
    node.create_subscription(JointState, "/joint_states", count("joints"), 10)
    node.create_subscription(Clock, "/clock", lambda m: clock.append(
        (time.monotonic(), m.clock.sec + m.clock.nanosec * 1e-9)) if measuring.is_set() else None, 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not node.count_publishers("/camera/camera/color/image_raw"):
            time.sleep(0.2)
        time.sleep(5.0)  # start-up transient: model build, first renders
        cpu = _cpu_seconds(node_process.pid), time.process_time()
        measuring.set()
        time.sleep(seconds)
        measuring.clear()
        cpu = _cpu_seconds(node_process.pid) - cpu[0], time.process_time() - cpu[1]
    finally:
        node_process.send_signal(signal.SIGINT)
        node_process.wait(timeout=20)
        executor.shutdown(timeout_sec=2.0)
        spin.join(timeout=5.0)
        node.destroy_node()
        rclpy.shutdown(context=context)
    factor = (clock[-1][1] - clock[0][1]) / (clock[-1][0] - clock[0][0]) if len(clock) > 1 else float("nan")
    print(f"graph: colour {counts['color'] / seconds:.1f} Hz, aligned depth {counts['depth'] / seconds:.1f} Hz, "
          f"joint states {counts['joints'] / seconds:.1f} Hz, real-time factor {factor:.2f} "
          f"(camera_rate {camera_rate}, real_time:=true, {seconds:.0f} s); CPU: bridge {cpu[0] / seconds:.0%} of a "
          f"core, this reader {cpu[1] / seconds:.0%} (Fast DDS transports: "
          f"{os.environ.get('FASTDDS_BUILTIN_TRANSPORTS', 'DEFAULT')})")


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process `pid` so far (/proc/PID/stat), all its threads."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--camera-rate", type=float, default=30.0)
    parser.add_argument("--part", choices=("core", "graph", "both"), default="both")
    args = parser.parse_args(argv)
    if args.part in ("core", "both"):
        core(args.seconds, args.camera_rate)
    if args.part in ("graph", "both"):
        graph(args.seconds, args.camera_rate)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
