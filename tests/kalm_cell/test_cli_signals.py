"""`kalm` under SIGTERM (a robot PC's `kill`, a CI timeout): the subcommand unwinds, so whatever it launched (a
`kalm run`'s or `kalm bench`'s cell graph) is stopped, not orphaned; exit status 143."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MAIN = ("import sys; from kalm_cell import cli; "
        "cli.SUBCOMMANDS['sleepy'] = ('tests.kalm_cell.sleepy_subcommand', 'a test subcommand'); "
        "sys.exit(cli.main(['sleepy']))")


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_sigterm_unwinds_the_subcommand_so_what_it_launched_is_stopped():
    process = subprocess.Popen([sys.executable, "-c", MAIN], cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    try:
        line = process.stdout.readline()
        assert line.startswith("child "), line
        child = int(line.split()[1])
        process.send_signal(signal.SIGTERM)
        output = process.communicate(timeout=30)[0]
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 143, output
    assert "child stopped" in output and "kalm sleepy: terminated (SIGTERM)" in output, output
    assert not alive(child)
