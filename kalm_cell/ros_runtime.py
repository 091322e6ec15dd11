"""How every KALM node process starts and stops (the one place that knows rclpy's shutdown traps).

`run_node(MyNode)` inits rclpy, spins the node on a MultiThreadedExecutor in a background thread, waits for
SIGINT/SIGTERM, then shuts down in the order that does not abort: executor.shutdown(), join the spin thread,
destroy the node, rclpy.shutdown() (calling rclpy.shutdown() while an executor still spins aborts, exit 134).
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable
from typing import Any


def run_node(make_node: Callable[[], Any], args: list[str] | None = None, threads: int = 4) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor

    rclpy.init(args=sys.argv if args is None else args, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    node = None
    executor = MultiThreadedExecutor(num_threads=threads)
    spin_error: list[BaseException] = []

    def spin() -> None:
        try:
            executor.spin()
        except ExternalShutdownException:
            pass
        except BaseException as exc:  # surfaced after shutdown
            spin_error.append(exc)
        finally:
            stop.set()

    try:
        try:
            node = make_node()
        except ValueError as exc:  # our user-fixable errors (SkillError, PolicyError, bad parameters) say what
            print(f"{getattr(make_node, '__name__', 'node')}: {exc}", file=sys.stderr)
            return 2
        executor.add_node(node)
        thread = threading.Thread(target=spin, name="kalm-spin", daemon=True)
        thread.start()
        while not stop.wait(0.1):
            pass
        executor.shutdown(timeout_sec=2.0)
        thread.join(timeout=5.0)
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if spin_error:
        raise spin_error[0]
    return 0
