"""Supervise the processes of a launch description: prefixed output, required nodes, staged shutdown.

Shutdown (Ctrl-C / SIGTERM to `kalm launch`, or a required process exiting): SIGINT to every child, then
SIGTERM after `sigint_timeout`, then SIGKILL after `sigterm_timeout`. A second Ctrl-C skips to the next stage.
A `kalm launch` that is killed outright (SIGKILL, a test's timeout) takes its children with it: each is started
with the kernel's parent-death signal set to SIGTERM, so no node outlives its supervisor.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from typing import IO

from kalm_cell.launcher.description import ProcessSpec

POLL_SECONDS = 0.05
PR_SET_PDEATHSIG = 1  # linux/prctl.h
_PRCTL = ctypes.CDLL(None, use_errno=True).prctl if sys.platform.startswith("linux") else None


def _die_with_parent() -> None:
    """In the child between fork and exec: SIGTERM when the supervisor dies. Only a call into libc, looked up
    before the fork, runs here (anything that takes a lock could deadlock in a child of a threaded parent)."""
    if _PRCTL is not None:
        _PRCTL(PR_SET_PDEATHSIG, signal.SIGTERM)


@dataclass
class Outcome:
    exit_code: int
    message: str


class Supervisor:
    def __init__(self, specs: list[ProcessSpec], sigint_timeout: float = 5.0, sigterm_timeout: float = 3.0,
                 out: IO[str] | None = None):
        self.specs = specs
        self.sigint_timeout = sigint_timeout
        self.sigterm_timeout = sigterm_timeout
        self.out = out or sys.stdout
        self._lock = threading.Lock()
        self._processes: list[tuple[ProcessSpec, subprocess.Popen]] = []
        self._readers: list[threading.Thread] = []
        self._stop_requests = 0

    def say(self, text: str) -> None:
        with self._lock:
            self.out.write(f"[kalm launch] {text}\n")
            self.out.flush()

    def request_stop(self, *_: object) -> None:
        self._stop_requests += 1

    def run(self) -> Outcome:
        width = max((len(s.name) for s in self.specs), default=0)
        try:
            for spec in self.specs:
                self._start(spec, width)
            outcome = self._watch()
        except OSError as exc:
            outcome = Outcome(1, f"cannot start '{spec.name}' ({spec.cmd[0]}): {exc}: stopping all")
        self._shutdown()
        for spec, process in self._processes:
            if process.returncode is not None and outcome.message.find(spec.name) < 0:
                self.say(f"{spec.name} stopped (exit code {process.returncode})")
        for reader in self._readers:
            reader.join(timeout=1.0)
        self.say(outcome.message)
        return outcome

    def _start(self, spec: ProcessSpec, width: int) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1", RCUTILS_COLORIZED_OUTPUT="0")
        process = subprocess.Popen(spec.cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env,
                                   start_new_session=True, text=True, bufsize=1, preexec_fn=_die_with_parent)
        self._processes.append((spec, process))
        self.say(f"started {spec.name} (pid {process.pid}){' [required]' if spec.required else ''}")
        reader = threading.Thread(target=self._relay, args=(spec.name.ljust(width), process), daemon=True)
        reader.start()
        self._readers.append(reader)

    def _relay(self, label: str, process: subprocess.Popen) -> None:
        assert process.stdout is not None
        for line in process.stdout:
            with self._lock:
                self.out.write(f"[{label}] {line}")
                self.out.flush()

    def _watch(self) -> Outcome:
        reported: set[int] = set()
        failed: list[str] = []
        while self._stop_requests == 0:
            running = 0
            for spec, process in self._processes:
                code = process.poll()
                if code is None:
                    running += 1
                    continue
                if process.pid in reported:
                    continue
                reported.add(process.pid)
                self.say(f"{spec.name} exited with code {code}")
                if code != 0:
                    failed.append(spec.name)
                if spec.required:
                    return Outcome(1 if code == 0 else code if code > 0 else 1,
                                   f"required process '{spec.name}' exited with code {code}: stopping all")
            if running == 0:
                if failed:
                    return Outcome(1, f"all processes exited; failed: {', '.join(failed)}")
                return Outcome(0, "all processes exited")
            time.sleep(POLL_SECONDS)
        return Outcome(0, "stopped on request")

    def _alive(self) -> list[subprocess.Popen]:
        return [p for _, p in self._processes if p.poll() is None]

    def _shutdown(self) -> None:
        stages = ((signal.SIGINT, self.sigint_timeout), (signal.SIGTERM, self.sigterm_timeout),
                  (signal.SIGKILL, 5.0))
        for signum, timeout in stages:
            alive = self._alive()
            if not alive:
                return
            if signum != signal.SIGINT:
                names = [s.name for s, p in self._processes if p in alive]
                self.say(f"sending {signal.Signals(signum).name} to {', '.join(names)}")
            for process in alive:
                _signal_group(process, signum)
            requests_at_stage = self._stop_requests
            deadline = time.monotonic() + timeout
            while self._alive() and time.monotonic() < deadline and self._stop_requests == requests_at_stage:
                time.sleep(POLL_SECONDS)


def _signal_group(process: subprocess.Popen, signum: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signum)
