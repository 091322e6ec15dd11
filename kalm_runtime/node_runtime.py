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


def declare(node: Any, name: str, default: Any, description: str, *, dynamic: bool = False) -> Any:
    """Declare a parameter (description, its default's type, read-only unless `dynamic`) and return its value.

    Every KALM node declares its parameters here. A node that reads a parameter once, at start-up, declares it
    read-only (the default): `ros2 param set` is then refused instead of silently doing nothing; `dynamic=True` is
    for a parameter the node reads again at each use. A float parameter also takes an integer (`camera_rate:=10`;
    rclpy alone refuses it with a traceback) and keeps the DOUBLE type; any other wrong type is a ValueError naming
    the parameter (`run_node` prints it on one line). A default that is a `rclpy.parameter.Parameter.Type`
    declares a parameter with no value: it returns None unless one is given at start-up.
    """
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.exceptions import InvalidParameterTypeException
    from rclpy.parameter import Parameter

    kind = default if isinstance(default, Parameter.Type) else Parameter.Type.from_parameter_value(default)
    descriptor = ParameterDescriptor(description=description, type=kind.value, read_only=not dynamic)
    if kind is Parameter.Type.DOUBLE:
        return _declare_float(node, name, float(default), descriptor)
    try:
        return node.declare_parameter(name, default, descriptor).value
    except InvalidParameterTypeException as exc:
        raise ValueError(f"parameter {name}: {exc}") from None


def _declare_float(node: Any, name: str, default: float, descriptor: Any) -> float:
    """Read the start-up value with any type, check it is a number, then declare the parameter as DOUBLE."""
    from rcl_interfaces.msg import ParameterDescriptor

    given = node.declare_parameter(name, default, ParameterDescriptor(dynamic_typing=True)).value
    node.undeclare_parameter(name)
    if isinstance(given, bool) or not isinstance(given, int | float):
        raise ValueError(f"parameter {name}: expected a number, got {given!r}")
    return node.declare_parameter(name, float(given), descriptor, ignore_override=True).value


def sensor_node(owner: Any) -> Any:
    """A companion node `<owner>_sensors` (same namespace) for the owner's high-rate subscriptions; `run_node`
    spins it on its own SingleThreadedExecutor; every call for the same owner returns the same node. It takes no
    command-line arguments (a `__node:=` remap would give it the owner's name): subscribe it to names the owner
    resolved (`owner.resolve_topic_name`: the owner's namespace and remaps)."""
    import rclpy

    companions = owner.__dict__.setdefault(SENSOR_NODES, [])
    if companions:  # one companion per owner: a second would share its name
        return companions[0]
    node = rclpy.create_node(f"{owner.get_name()}_sensors", namespace=owner.get_namespace(), context=owner.context,
                             use_global_arguments=False, start_parameter_services=False)
    companions.append(node)
    return node


class SpinThread:
    """`executor.spin()` in a daemon thread, and its orderly stop (`stop`: executor.shutdown(), then join).

    rclpy 7.1's `Executor.shutdown` destroys the executor's guard condition at once (its wait for running
    callbacks is skipped: it tests the flag it has just set), so a `spin()` that is building its next wait set
    then raises in its thread ("'NoneType' object has no attribute 'handle'"). An error raised once `stop` began
    is that teardown, and is dropped; one raised before is kept in `error`. `on_exit` runs when the thread ends.
    """

    def __init__(self, executor: Any, name: str = "kalm-spin", on_exit: Callable[[], None] | None = None) -> None:
        self.executor = executor
        self.error: BaseException | None = None
        self._on_exit = on_exit
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> SpinThread:
        self._thread.start()
        return self

    def _run(self) -> None:
        from rclpy.executors import ExternalShutdownException

        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass
        except BaseException as exc:
            if not self._stopping.is_set():
                self.error = exc
        finally:
            if self._on_exit is not None:
                self._on_exit()

    def stop(self, shutdown_timeout: float = 2.0, join_timeout: float = 5.0) -> None:
        self._stopping.set()
        self.executor.shutdown(timeout_sec=shutdown_timeout)
        self._thread.join(timeout=join_timeout)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()


def wants_help(args: list[str]) -> bool:
    """Whether the command line asks for help (`-h` / `--help` before any `--ros-args`)."""
    own = args[1:args.index("--ros-args")] if "--ros-args" in args else args[1:]
    return "-h" in own or "--help" in own


def node_help(make_node: Callable[[], Any], program: str) -> str:
    """Usage of a node executable: its module's summary and how to pass parameters. Printing it proves the
    executable's interpreter sees the KALM packages (the node's module is imported by then)."""
    import os

    module = sys.modules.get(getattr(make_node, "__module__", ""), None)
    summary = (getattr(module, "__doc__", None) or "a KALM node").strip().split("\n\n")[0]
    return (f"usage: {os.path.basename(program)} [--ros-args -p NAME:=VALUE ... | --params-file FILE]\n\n{summary}\n\n"
            "Parameters and their defaults: the node's file in kalm_bringup's share/kalm_bringup/config/, or "
            "`ros2 param describe <node> <name>` while it runs.")


def run_node(make_node: Callable[[], Any], args: list[str] | None = None, threads: int = 4) -> int:
    argv = sys.argv if args is None else args
    if wants_help(argv):
        print(node_help(make_node, argv[0] if argv else "node"))
        return 0
    import rclpy
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor

    from kalm_runtime.compute import configure_blas

    configure_blas()

    rclpy.init(args=argv, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    node = None
    executor = MultiThreadedExecutor(num_threads=threads)
    executors = [executor]
    spinners: list[SpinThread] = []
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
        spinners = [SpinThread(e, f"kalm-spin-{i}", on_exit=stop.set).start() for i, e in enumerate(executors)]
        while not stop.wait(0.1):
            pass
        for spinner in spinners:
            spinner.stop()
    finally:
        if node is not None:
            for sensors in getattr(node, SENSOR_NODES, []):
                sensors.destroy_node()
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    errors = [spinner.error for spinner in spinners if spinner.error is not None]
    if errors:  # surfaced after shutdown
        raise errors[0]
    return 0


def wait_for(predicate: Callable[[], Any], timeout: float = 20.0, period: float = 0.05) -> bool:
    """Poll `predicate` until it is truthy or `timeout` s pass; whether it became truthy."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period)
    return bool(predicate())
