"""How every KALM node process starts and stops (the one place that knows rclpy's shutdown traps).

`run_node(MyNode)` inits rclpy, spins the node on a MultiThreadedExecutor in a background thread, waits for
SIGINT/SIGTERM, then shuts down in the order that does not abort: executor.shutdown(), join the spin thread,
destroy the node, rclpy.shutdown() (calling rclpy.shutdown() while an executor still spins aborts, exit 134).

High-rate subscriptions (joint states, camera frames) go on a `sensor_node(owner)`: a companion node that
`run_node` spins on a SingleThreadedExecutor of its own. rclpy 7.1's MultiThreadedExecutor wakes several times
per message with nothing to take: for a 100 Hz /joint_states subscriber in the sim cell graph, 1,300 wake-ups a
second against 200 for a SingleThreadedExecutor (benchmarks/executor_wakeups.py); the idle executive took 0.76 of
a core before its subscriptions moved, 0.04 after (`docs/benchmarks.md`, node CPU and executors).
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable
from typing import Any

SENSOR_NODES = "_kalm_sensor_nodes"


def declare(node: Any, name: str, default: Any, description: str) -> Any:
    """Declare a parameter with its description and return its value.

    A float parameter also takes an integer (`camera_rate:=10`; rclpy alone refuses it with a traceback), and
    any other wrong type is a ValueError naming the parameter (`run_node` prints it on one line). A default that
    is a `rclpy.parameter.Parameter.Type` declares a parameter with no value: it returns None until one is set.
    """
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.exceptions import InvalidParameterTypeException
    from rclpy.parameter import Parameter

    number = isinstance(default, float)
    descriptor = ParameterDescriptor(description=description, dynamic_typing=number)
    try:
        value = node.declare_parameter(name, default, descriptor).value
    except InvalidParameterTypeException as exc:
        raise ValueError(f"parameter {name}: {exc}") from None
    if isinstance(default, Parameter.Type):
        return value
    if number:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"parameter {name}: expected a number, got {value!r}")
        value = float(value)
        node.set_parameters([Parameter(name, value=value)])
    return value


def sensor_node(owner: Any) -> Any:
    """A companion node `<owner>_sensors` (same namespace) for the owner's high-rate subscriptions; `run_node`
    spins it on its own SingleThreadedExecutor. It takes no command-line arguments (a `__node:=` remap would give
    it the owner's name): topics come from the owner's parameters."""
    import rclpy

    node = rclpy.create_node(f"{owner.get_name()}_sensors", namespace=owner.get_namespace(), context=owner.context,
                             use_global_arguments=False, start_parameter_services=False)
    owner.__dict__.setdefault(SENSOR_NODES, []).append(node)
    return node


def run_node(make_node: Callable[[], Any], args: list[str] | None = None, threads: int = 4) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor

    from kalm_cell.compute import configure_blas

    configure_blas()

    rclpy.init(args=sys.argv if args is None else args, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    node = None
    executor = MultiThreadedExecutor(num_threads=threads)
    executors = [executor]
    spin_error: list[BaseException] = []

    def spin(executor) -> None:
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
        for sensors in getattr(node, SENSOR_NODES, []):
            executors.append(SingleThreadedExecutor())
            executors[-1].add_node(sensors)
        spinners = [threading.Thread(target=spin, args=(e,), name=f"kalm-spin-{i}", daemon=True)
                    for i, e in enumerate(executors)]
        for thread in spinners:
            thread.start()
        while not stop.wait(0.1):
            pass
        for each in executors:
            each.shutdown(timeout_sec=2.0)
        for thread in spinners:
            thread.join(timeout=5.0)
    finally:
        if node is not None:
            for sensors in getattr(node, SENSOR_NODES, []):
                sensors.destroy_node()
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if spin_error:
        raise spin_error[0]
    return 0
