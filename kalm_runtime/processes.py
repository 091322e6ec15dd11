"""Stopping a child process the way a user does: SIGINT (Ctrl-C), then SIGKILL if it does not end in time."""

from __future__ import annotations

import signal
import subprocess


def stop_process(process: subprocess.Popen, timeout: float = 20.0, sig: int = signal.SIGINT) -> str:
    """Send `sig` (SIGINT by default) unless the process already ended, SIGKILL after `timeout` s; everything it
    printed on its piped output ("" if not piped)."""
    if process.poll() is None:
        process.send_signal(sig)
    try:
        output, _ = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        output, _ = process.communicate()
    return output or ""
