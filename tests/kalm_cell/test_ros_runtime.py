"""kalm_cell.ros_runtime.declare: parameters with descriptions, integers for floats, named type errors."""

from __future__ import annotations

import pytest


@pytest.fixture
def node_with(ros):
    import rclpy
    from rclpy.parameter import Parameter

    made = []

    def make(**overrides):
        node = rclpy.create_node(f"runtime_test_{len(made)}", context=ros.context,
                                 parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
        made.append(node)
        return node

    yield make
    for node in made:
        node.destroy_node()


def test_a_float_parameter_takes_an_integer(node_with):
    from kalm_cell.ros_runtime import declare

    node = node_with(camera_rate=10)
    value = declare(node, "camera_rate", 30.0, "Hz of frames")
    assert value == 10.0 and isinstance(value, float)
    assert node.get_parameter("camera_rate").value == 10.0
    assert isinstance(node.get_parameter("camera_rate").value, float)
    assert node.describe_parameter("camera_rate").description == "Hz of frames"


def test_defaults_and_other_types_are_kept(node_with):
    from kalm_cell.ros_runtime import declare

    node = node_with()
    assert declare(node, "rate", 30.0, "Hz") == 30.0
    assert declare(node, "name", "base", "frame") == "base"
    assert declare(node, "count", 16, "candidates") == 16


@pytest.mark.parametrize(("default", "given"), [(30.0, "fast"), (30.0, True), (16, "many"), ("base", 3)])
def test_a_wrong_type_is_an_error_naming_the_parameter(node_with, default, given):
    from kalm_cell.ros_runtime import declare

    node = node_with(setting=given)
    with pytest.raises(ValueError, match="parameter setting"):
        declare(node, "setting", default, "a setting")


def test_spin_until_runs_callbacks_and_returns_once_asked_to_stop():
    """The background spin every harness uses ends on its own when asked, so the executor is shut down only after
    it has stopped waiting (executor.shutdown under a still-spinning `spin()` killed the thread under load)."""
    import threading
    import time

    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    from kalm_cell.ros_runtime import spin_until

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("spin_until_test", context=context)
    executor = MultiThreadedExecutor(num_threads=2, context=context)
    executor.add_node(node)
    ticks: list[float] = []
    node.create_timer(0.01, lambda: ticks.append(time.monotonic()))
    stop = threading.Event()
    errors: list[BaseException] = []

    def spin() -> None:
        try:
            spin_until(executor, stop)
        except BaseException as exc:  # reported by the test below
            errors.append(exc)

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 10.0
        while len(ticks) < 5 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(ticks) >= 5, "the timer never ran under spin_until"
        stop.set()
        thread.join(timeout=2.0)
        assert not thread.is_alive(), "spin_until did not return after stop was set"
    finally:
        stop.set()
        thread.join(timeout=2.0)
        executor.shutdown(timeout_sec=2.0)
        node.destroy_node()
        rclpy.shutdown(context=context)
    assert errors == []
