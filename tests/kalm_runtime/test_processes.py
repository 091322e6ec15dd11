"""Stopping child processes: SIGINT first, SIGKILL when it is ignored, the output kept."""

from __future__ import annotations

import subprocess
import sys
import time

from kalm_runtime.processes import stop_process

IGNORES_SIGINT = "import signal, sys, time; signal.signal(signal.SIGINT, signal.SIG_IGN); print('up', flush=True); " \
                 "time.sleep(60)"


def python(code: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_sigint_ends_a_process_and_its_output_is_returned():
    process = python("import time; print('hello', flush=True); time.sleep(60)")
    assert process.stdout.readline() == "hello\n"
    output = stop_process(process, timeout=10)
    assert process.returncode != 0 and "KeyboardInterrupt" in output


def test_a_process_that_ignores_sigint_is_killed_after_the_timeout():
    process = python(IGNORES_SIGINT)
    assert process.stdout.readline() == "up\n"
    started = time.monotonic()
    stop_process(process, timeout=0.5)
    assert process.returncode == -9 and time.monotonic() - started < 5


def test_an_ended_process_is_not_signalled():
    process = python("print('done')")
    process.wait()
    assert stop_process(process) == "done\n" and process.returncode == 0
