"""kalm_runtime.node_runtime: declare (parameters with descriptions, integers for floats, named type errors) and
SpinThread (an error of the executor's teardown is dropped, one before it kept)."""

from __future__ import annotations

import threading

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
    from kalm_runtime.node_runtime import declare

    node = node_with(camera_rate=10)
    value = declare(node, "camera_rate", 30.0, "Hz of frames")
    assert value == 10.0 and isinstance(value, float)
    assert node.get_parameter("camera_rate").value == 10.0
    assert isinstance(node.get_parameter("camera_rate").value, float)
    assert node.describe_parameter("camera_rate").description == "Hz of frames"


def test_defaults_and_other_types_are_kept(node_with):
    from kalm_runtime.node_runtime import declare

    node = node_with()
    assert declare(node, "rate", 30.0, "Hz") == 30.0
    assert declare(node, "name", "base", "frame") == "base"
    assert declare(node, "count", 16, "candidates") == 16


@pytest.mark.parametrize(("default", "given"), [(30.0, "fast"), (30.0, True), (16, "many"), ("base", 3)])
def test_a_wrong_type_is_an_error_naming_the_parameter(node_with, default, given):
    from kalm_runtime.node_runtime import declare

    node = node_with(setting=given)
    with pytest.raises(ValueError, match="parameter setting"):
        declare(node, "setting", default, "a setting")


class TornDownExecutor:
    """Stands in for an executor whose spin() raises: at once (`early`), or as rclpy 7.1's does when shutdown()
    destroys its guard condition under a spin() building its next wait set."""

    def __init__(self, early: bool = False) -> None:
        self.early = early
        self.shut_down = threading.Event()

    def spin(self) -> None:
        if not self.early:
            self.shut_down.wait(5.0)
        raise AttributeError("'NoneType' object has no attribute 'handle'")

    def shutdown(self, timeout_sec: float | None = None) -> bool:
        self.shut_down.set()
        return True


def test_an_error_of_the_executors_own_teardown_is_dropped():
    from kalm_runtime.node_runtime import SpinThread

    exits = []
    spinner = SpinThread(TornDownExecutor(), on_exit=lambda: exits.append(True)).start()
    spinner.stop()
    assert not spinner.alive and spinner.error is None and exits == [True]


def test_an_error_before_the_stop_is_kept():
    from kalm_runtime.node_runtime import SpinThread

    stopped = threading.Event()
    spinner = SpinThread(TornDownExecutor(early=True), on_exit=stopped.set).start()
    assert stopped.wait(5.0)
    spinner.stop()
    assert isinstance(spinner.error, AttributeError)


def test_a_real_executor_spins_callbacks_and_stops_cleanly():
    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    from kalm_runtime.node_runtime import SpinThread

    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        for round_ in range(5):
            node = rclpy.create_node(f"spin_thread_test_{round_}", context=context)
            ticked = threading.Event()
            node.create_timer(0.01, ticked.set)
            executor = MultiThreadedExecutor(num_threads=2, context=context)
            executor.add_node(node)
            spinner = SpinThread(executor).start()
            assert ticked.wait(5.0), "the spun timer never fired"
            spinner.stop()
            assert not spinner.alive and spinner.error is None
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
