"""A `kalm` subcommand for tests: starts a child process, prints its pid, waits, and stops the child on the way
out (as `kalm run` / `kalm bench` stop the graph they launched)."""

from __future__ import annotations

import subprocess
import sys
import time


def add_arguments(parser) -> None:
    parser.add_argument("--seconds", type=float, default=60.0)


def run(args) -> int:
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    print(f"child {child.pid}", flush=True)
    try:
        time.sleep(args.seconds)
    finally:
        child.terminate()
        child.wait(timeout=10)
        print("child stopped", flush=True)
    return 0
