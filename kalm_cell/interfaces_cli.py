"""`kalm interfaces`: say whether the kalm_msgs build is importable, and how to fix it if not."""

from __future__ import annotations

import argparse

from kalm_runtime.errors import CliError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quiet", action="store_true", help="print nothing on success")


def run(args: argparse.Namespace) -> int:
    from kalm_msgs_py.interfaces import require_interfaces

    try:
        modules = require_interfaces()
    except ImportError as exc:
        raise CliError(str(exc)) from None
    if not args.quiet:
        for module in modules:
            print(f"ok: {module.__name__} ({module.__file__})")
    return 0
