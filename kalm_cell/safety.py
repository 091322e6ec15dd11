"""The safety layer every bridge (simulated or real) applies before anything moves.

The checks and their limits are defined once, in `kalm_planner.safety` (the planner runs the same guard on what
it returns, so a feasible plan is one the bridges accept); the bridges use them from here. A trajectory is
rejected, with every violation named by its limit and waypoint, unless: its joints are exactly the 7 arm joints;
it has at least 2 points, no negative time and a duration > 0; it starts at the current joint state; every
waypoint is inside the position limits less a margin; finite-difference joint velocities and accelerations are
inside the (scaled) published limits; the tool stays inside the workspace box and under a speed cap; the densely
interpolated path is free of self-collision and table collision; the joint state it starts from is fresh
(watchdog); gripper values are in [0, 1].

Kinematics, limits, collision geometry and the workspace come from `kalm_planner` (the same description the
planner and the MuJoCo cell use), so the bridges check exactly what the planner planned against.
"""

from __future__ import annotations

from kalm_planner.safety import SafetyGuard, SafetySettings, Violation

__all__ = ["SafetyGuard", "SafetySettings", "Violation"]
