"""What every cell bridge's ExecuteTrajectory server shares (node side: imports rclpy)."""

from __future__ import annotations

import threading

from rclpy.action import GoalResponse


class OneTrajectoryAtATime:
    """A bridge executes one trajectory at a time: a goal that arrives while one executes is rejected, not queued
    (a queued motion would start from a state nobody checked). Use `accept` as the goal callback and hold
    `running` while executing."""

    def __init__(self, logger) -> None:
        self.running = threading.Lock()
        self._logger = logger

    def accept(self, _goal) -> GoalResponse:
        if self.running.locked():
            self._logger.warning("rejected a trajectory: another one is executing")
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT
