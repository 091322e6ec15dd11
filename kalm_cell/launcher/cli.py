"""`kalm launch FILE.launch.yaml [name:=value ...]`."""

from __future__ import annotations

import argparse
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
    supervisor = Supervisor(specs, args.sigint_timeout, args.sigterm_timeout)
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, supervisor.request_stop)
    return supervisor.run().exit_code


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
