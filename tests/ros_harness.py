"""In-process rclpy harness for tests (fixture `ros`) and a polling helper."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

import pytest


class RosHarness:
    """An rclpy context + node spun on a background executor, torn down in the order that does not abort."""

    def __init__(self, name: str):
        import rclpy
        from rclpy.executors import MultiThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = MultiThreadedExecutor(num_threads=2, context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        with contextlib.suppress(ExternalShutdownException):
            self.executor.spin()

    def close(self) -> None:
        import rclpy

        self.executor.shutdown(timeout_sec=2.0)
        self._thread.join(timeout=5.0)
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


@pytest.fixture
def ros() -> Iterator[RosHarness]:
    harness = RosHarness("kalm_test_client")
    yield harness
    harness.close()


def wait_for(predicate, timeout: float = 20.0, period: float = 0.05) -> bool:
    """Poll `predicate` until it is truthy or `timeout` passes; returns whether it became truthy."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period)
    return bool(predicate())
