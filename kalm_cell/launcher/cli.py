"""`kalm launch FILE.launch.yaml [name:=value ...]`."""

from __future__ import annotations

import argparse
import os
import shlex
import signal
from pathlib import Path

from kalm_cell.launcher.description import LaunchFileError, package_share, parse_launch_file
from kalm_cell.launcher.runner import Supervisor
from kalm_runtime.errors import CliError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="launch file path, or PACKAGE FILE as with ros2 launch")
    parser.add_argument("arguments", nargs="*", metavar="name:=value",
                        help="launch arguments (or the launch file name after a package name)")
    parser.add_argument("--print", dest="print_only", action="store_true",
                        help="print the resolved commands and exit without starting anything")
    parser.add_argument("--beside-running", action="store_true",
                        help="start even when nodes of these names already run on this ROS domain")
    parser.add_argument("--sigint-timeout", type=float, default=5.0,
                        help="seconds to wait after SIGINT before SIGTERM (default 5)")
    parser.add_argument("--sigterm-timeout", type=float, default=3.0,
                        help="seconds to wait after SIGTERM before SIGKILL (default 3)")


def run(args: argparse.Namespace) -> int:
    path, pairs = _resolve_file(args.file, args.arguments)
    arguments = _parse_pairs(pairs)
    try:
        specs = parse_launch_file(path, arguments)
    except LaunchFileError as exc:
        raise CliError(str(exc)) from None
    if args.print_only:
        for spec in specs:
            print(f"{spec.name}{' [required]' if spec.required else ''}: {shlex.join(spec.cmd)}")
        return 0
    if not specs:
        raise CliError(f"{path}: nothing to launch")
    if not args.beside_running:
        _refuse_running(path, specs)
    supervisor = Supervisor(specs, args.sigint_timeout, args.sigterm_timeout)
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, supervisor.request_stop)
    return supervisor.run().exit_code


def _refuse_running(path: Path, specs: list, listen: float = 1.5) -> None:
    """A CliError when a node the file names already runs on this ROS domain: a second graph on the same names
    would answer the same services and topics as the first (two executives driving one bridge, ...)."""
    ours = {spec.node for spec in specs if spec.node}
    if not ours or not (running := sorted(ours & _graph_nodes(ours, listen))):
        return
    domain = os.environ.get("ROS_DOMAIN_ID", "0")
    raise CliError(f"{path}: node(s) {', '.join(running)} already run on ROS domain {domain}: a second graph on the "
                   "same names would answer beside them. Stop that graph (Ctrl-C in the shell that launched it), "
                   "launch in another namespace (namespace:=NAME), or pass --beside-running")


def _graph_nodes(wanted: set[str], listen: float) -> set[str]:
    """The nodes on the graph, after discovery has had `listen` s (or as soon as one of `wanted` shows)."""
    import time

    import rclpy

    from kalm_cell.graph_watch import GraphWatch

    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node(f"kalm_launch_probe_{os.getpid()}", context=context, start_parameter_services=False)
        watch, deadline = GraphWatch(node), time.monotonic() + listen
        while not (found := watch.nodes()) & wanted and time.monotonic() < deadline:
            time.sleep(0.1)
        node.destroy_node()
        return found
    finally:
        rclpy.shutdown(context=context)


def _resolve_file(first: str, rest: list[str]) -> tuple[Path, list[str]]:
    """`kalm launch FILE ...` or, as with ros2 launch, `kalm launch PACKAGE FILE ...`."""
    if Path(first).is_file() or first.endswith((".yaml", ".yml")) or not rest or ":=" in rest[0]:
        return Path(first), rest
    try:
        return package_share(first) / "launch" / rest[0], rest[1:]
    except LaunchFileError as exc:
        raise CliError(str(exc)) from None


def _parse_pairs(pairs: list[str]) -> dict[str, str]:
    arguments = {}
    for pair in pairs:
        name, sep, value = pair.partition(":=")
        if not sep or not name:
            raise CliError(f"launch argument '{pair}' is not of the form name:=value")
        arguments[name] = value
    return arguments
