"""Suite-wide settings: an isolated ROS 2 domain per run, and deliberate torch threads."""

from __future__ import annotations

import os
import random

# Every pytest run gets its own DDS domain on localhost only, so parallel runs (CI, developers) never see
# each other's nodes: a random one, moved on from while another run's nodes show up in it. Set before the tests'
# nodes start; child processes inherit it.
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("KALM_TORCH_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


from tests.ros_harness import graph_domain, quiet_domain, ros, ros_module  # noqa: E402,F401  (fixtures)

if "ROS_DOMAIN_ID" not in os.environ:
    os.environ["ROS_DOMAIN_ID"] = str(quiet_domain(random.SystemRandom().randint(1, 100)))
