"""kalm_runtime.node_runtime: declare (parameters with descriptions and types, read-only unless dynamic, integers for
floats, named type errors) and SpinThread (an error of the executor's teardown is dropped, one before it kept)."""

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
    from rclpy.parameter import Parameter

    from kalm_runtime.node_runtime import declare

    node = node_with(camera_rate=10)
    value = declare(node, "camera_rate", 30.0, "Hz of frames")
    assert value == 10.0 and isinstance(value, float)
    assert node.get_parameter("camera_rate").value == 10.0
    assert isinstance(node.get_parameter("camera_rate").value, float)
    assert node.describe_parameter("camera_rate").description == "Hz of frames"
    assert node.describe_parameter("camera_rate").type == Parameter.Type.DOUBLE.value


def test_defaults_and_other_types_are_kept(node_with):
    from kalm_runtime.node_runtime import declare

    node = node_with()
    assert declare(node, "rate", 30.0, "Hz") == 30.0
    assert declare(node, "name", "base", "frame") == "base"
    assert declare(node, "count", 16, "candidates") == 16


def test_a_start_up_parameter_is_read_only_and_refuses_a_set(node_with):
    from rclpy.parameter import Parameter

    from kalm_runtime.node_runtime import declare

    node = node_with()
    declare(node, "skill_dir", "", "skill directory")
    declare(node, "rate", 30.0, "Hz")
    descriptor = node.describe_parameter("skill_dir")
    assert descriptor.read_only and descriptor.type == Parameter.Type.STRING.value
    assert descriptor.description == "skill directory"
    results = node.set_parameters([Parameter("skill_dir", value="/elsewhere"), Parameter("rate", value=5.0)])
    assert [r.successful for r in results] == [False, False]
    assert "read-only" in results[0].reason
    assert node.get_parameter("skill_dir").value == "" and node.get_parameter("rate").value == 30.0


def test_a_start_up_parameter_refuses_a_set_over_the_graph(ros, node_with):
    """`ros2 param set` (the node's set_parameters service) is refused, as the call in-process is."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from kalm_runtime.node_runtime import SpinThread, declare

    node = node_with()
    declare(node, "candidates", 16, "trajectories per trial")
    declare(node, "frame_wait", 10.0, "s", dynamic=True)
    executor = SingleThreadedExecutor(context=ros.context)
    executor.add_node(node)
    spinner = SpinThread(executor).start()
    try:
        request = SetParameters.Request(parameters=[Parameter("candidates", value=4).to_parameter_msg(),
                                                    Parameter("frame_wait", value=2.0).to_parameter_msg()])
        response = ros.call(SetParameters, f"/{node.get_name()}/set_parameters", request, timeout=10.0)
    finally:
        spinner.stop()
    assert [r.successful for r in response.results] == [False, True]
    assert node.get_parameter("candidates").value == 16 and node.get_parameter("frame_wait").value == 2.0


def test_a_dynamic_parameter_keeps_its_type(node_with):
    from rclpy.parameter import Parameter

    from kalm_runtime.node_runtime import declare

    node = node_with(frame_wait=3)
    assert declare(node, "frame_wait", 10.0, "s", dynamic=True) == 3.0
    assert not node.describe_parameter("frame_wait").read_only
    assert node.set_parameters([Parameter("frame_wait", value=4.5)])[0].successful
    assert not node.set_parameters([Parameter("frame_wait", value="slow")])[0].successful
    assert node.get_parameter("frame_wait").value == 4.5


def test_a_parameter_without_a_default_takes_its_start_up_value(node_with):
    from rclpy.parameter import Parameter

    from kalm_runtime.node_runtime import declare

    assert declare(node_with(), "camera_pose", Parameter.Type.DOUBLE_ARRAY, "pose") is None
    node = node_with(camera_pose=[1.0, 2.0])
    assert list(declare(node, "camera_pose", Parameter.Type.DOUBLE_ARRAY, "pose")) == [1.0, 2.0]
    assert node.describe_parameter("camera_pose").read_only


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
