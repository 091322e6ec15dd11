"""Suite-wide settings: an isolated ROS 2 domain per run, deliberate torch threads, Ctrl-C's signal delivered."""

from __future__ import annotations

import os
import random
import signal

# A suite started with SIGINT ignored (under nohup, or as a background job of a non-interactive shell) passes the
# ignoring on to every child process, and the tests that stop a node or a `kalm` command with SIGINT, as a user's
# Ctrl-C does, then see it run on (3 failures in such a run). A handler, unlike an ignore, is reset at exec.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

# Every pytest run gets its own DDS domain on localhost only, so parallel runs (CI, developers) never see
# each other's nodes: a random one, moved on from while another run's nodes show up in it. Set before the tests'
# nodes start; child processes inherit it.
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("KALM_TORCH_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


from tests.ros_harness import graph_domain, quiet_domain, ros, ros_module, xdist_worker  # noqa: E402,F401


def _pick_suite_domain() -> None:
    """A domain the user exported is kept in a plain run; each xdist worker takes one of its own (its workers
    inherit the controller's environment, so they would otherwise all share one)."""
    given = os.environ.get("ROS_DOMAIN_ID")
    if given is not None and xdist_worker()[1] == 1 and "KALM_TEST_DOMAIN_PICKED" not in os.environ:
        return
    start = int(given) if given is not None else random.SystemRandom().randint(1, 100)
    os.environ["ROS_DOMAIN_ID"] = str(quiet_domain(start))
    os.environ["KALM_TEST_DOMAIN_PICKED"] = "1"


_pick_suite_domain()
