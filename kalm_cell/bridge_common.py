"""The base every cell bridge stands on: its ExecuteTrajectory server's goal lifecycle (node side: imports rclpy).

A bridge is a `Node` that also derives from `TrajectoryBridge`, implements `run_trajectory` (check, then move the
arm, real or simulated) and `final_joint_state`, and calls `serve_trajectories(action_name)` once in its
constructor. The base runs one trajectory at a time, decodes each goal, turns every exception into an abort whose
message names the cause (never an empty one), sets the goal's end state and fills the result's final joint state.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import CallbackGroup, ReentrantCallbackGroup

from kalm_msgs.action import ExecuteTrajectory
from kalm_msgs_py import MessageFormatError
from kalm_msgs_py.trajectory import JointTrajectoryData, joint_trajectory_to_data


@dataclass(frozen=True)
class Outcome:
    """How a trajectory goal ended: `message` is the result's message, and for a failure the reason."""

    status: Literal["succeeded", "aborted", "canceled"]
    message: str
    points_executed: int = 0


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


class TrajectoryBridge(ABC):
    """Mix into a bridge `Node` (before `Node` in the bases) to serve kalm_msgs/action/ExecuteTrajectory."""

    gate: OneTrajectoryAtATime

    @abstractmethod
    def run_trajectory(self, goal_handle: Any, trajectory: JointTrajectoryData, gripper: np.ndarray) -> Outcome:
        """Check and execute one decoded trajectory; watch `goal_handle.is_cancel_requested` while moving and
        publish feedback on it. Raise or return an aborted Outcome to fail; the base sets the goal's state."""

    @abstractmethod
    def final_joint_state(self) -> Any | None:
        """The arm's latest sensor_msgs/JointState for the result, or None when none is known yet."""

    def serve_trajectories(self, action_name: str, callback_group: CallbackGroup | None = None) -> ActionServer:
        self.gate = OneTrajectoryAtATime(self.get_logger())
        return ActionServer(self, ExecuteTrajectory, action_name, execute_callback=self._execute_goal,
                            goal_callback=self.gate.accept, cancel_callback=lambda _: CancelResponse.ACCEPT,
                            callback_group=callback_group or ReentrantCallbackGroup())

    def _execute_goal(self, goal_handle: Any) -> ExecuteTrajectory.Result:
        with self.gate.running:
            try:
                trajectory = joint_trajectory_to_data(goal_handle.request.trajectory)
                gripper = np.asarray(goal_handle.request.gripper, dtype=float)
                outcome = self.run_trajectory(goal_handle, trajectory, gripper)
            except MessageFormatError as exc:
                outcome = Outcome("aborted", f"invalid trajectory: {exc}")
            except Exception as exc:  # an execute callback that raises would abort the goal with no message
                outcome = Outcome("aborted", f"bridge error: {type(exc).__name__}: {exc}")
            return self._end_goal(goal_handle, outcome)

    def _end_goal(self, goal_handle: Any, outcome: Outcome) -> ExecuteTrajectory.Result:
        message = outcome.message or f"{outcome.status} (the bridge gave no reason)"
        if outcome.status == "succeeded":
            goal_handle.succeed()
        elif outcome.status == "canceled":
            goal_handle.canceled()
        else:
            self.get_logger().error(message)
            goal_handle.abort()
        result = ExecuteTrajectory.Result(success=outcome.status == "succeeded", message=message,
                                          points_executed=outcome.points_executed)
        final = self.final_joint_state()
        if final is not None:
            result.final_state = final
        return result
