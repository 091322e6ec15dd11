"""The base every cell bridge stands on: its ExecuteTrajectory server's goal lifecycle (node side: imports rclpy).

A bridge is a `Node` that also derives from `TrajectoryBridge`, implements `run_trajectory` (check, then move the
arm, real or simulated) and `final_joint_state`, and calls `serve_trajectories(action_name)` once in its
constructor. The base runs one trajectory at a time, decodes each goal, turns every exception into an abort whose
message names the cause (never an empty one), sets the goal's end state and fills the result's final joint state.

No motion outlives its commander: `stop_requested(goal_handle)`, which a bridge's `run_trajectory` polls while the
arm moves, says why it must stop now: the goal was cancelled, its client stopped proving it is alive (the lease:
kalm_runtime.action_client's heartbeats of the goal's id on `<action>/heartbeat`, at most `client_lease` s apart),
or the bridge is shutting down (`stop_motions`, first thing in a bridge's `destroy_node`). A goal whose client
sends no heartbeat within `heartbeat_wait` s is aborted before anything moves.
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import CallbackGroup, ReentrantCallbackGroup
from rclpy.executors import SingleThreadedExecutor
from unique_identifier_msgs.msg import UUID

from kalm_msgs.action import ExecuteTrajectory
from kalm_msgs_py import MessageFormatError
from kalm_msgs_py.trajectory import JointTrajectoryData, joint_trajectory_to_data
from kalm_runtime.action_client import HEARTBEAT_QOS, heartbeat_topic
from kalm_runtime.node_runtime import declare, sensor_node

POLL = 0.005  # s between checks while a goal waits for its first heartbeat
LEASE_TICK = 0.02  # s between judgements of the running goal's lease
LEASE_CONFIRM = 0.05  # s the heartbeat executor runs past a lease's deadline before the lease is lost
SHUTDOWN_STOP = 3.0  # s `stop_motions` waits for a running goal to stop (a Franka cancel answer included)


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


@dataclass(frozen=True)
class Stop:
    """Why a running goal must stop now, and the state it then ends in."""

    status: Literal["canceled", "aborted"]
    reason: str


class GoalLease:
    """The running goal's lease: it holds while heartbeats carrying the goal's id arrive at most `lease` s apart
    (`lease` 0: no lease, every goal holds).

    The verdict is reached on the thread that receives the heartbeats (`tick`, from a timer on the same executor),
    never on the goal's thread: after a stall of the whole bridge process the goal's thread may run before the
    queued heartbeats are taken, and would read a live client as a dead one. The lease is lost only once the
    receiving executor has run for `confirm` s past the deadline without a heartbeat. Thread-safe."""

    def __init__(self, lease: float, confirm: float = LEASE_CONFIRM) -> None:
        self.lease = lease
        self.confirm = confirm
        self._lock = threading.Lock()
        self._goal: bytes | None = None
        self._last: float | None = None  # time.monotonic() of the running goal's latest heartbeat
        self._overdue_since: float | None = None  # first tick that found the lease past its deadline
        self._lost = False

    def start(self, goal_id: bytes) -> None:
        with self._lock:
            self._goal, self._last, self._overdue_since, self._lost = goal_id, None, None, False

    def end(self) -> None:
        with self._lock:
            self._goal = self._last = self._overdue_since = None
            self._lost = False

    def heard(self, message: UUID, now: float | None = None) -> None:
        with self._lock:
            if self._goal is not None and bytes(message.uuid) == self._goal and not self._lost:
                self._last = time.monotonic() if now is None else now
                self._overdue_since = None

    def tick(self, now: float | None = None) -> None:
        """Judge the lease (call periodically from the executor that delivers `heard`)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            if self.lease <= 0 or self._last is None or self._lost or now - self._last <= self.lease:
                self._overdue_since = None
                return
            if self._overdue_since is None:
                self._overdue_since = now
            self._lost = now - self._overdue_since >= self.confirm

    @property
    def started(self) -> bool:
        """Whether the running goal's first heartbeat has arrived (always, without a lease)."""
        with self._lock:
            return self.lease <= 0 or self._last is not None

    def lost(self) -> str | None:
        """Why the lease no longer holds, or None while it does."""
        with self._lock:
            if not self._lost:
                return None
        return f"client stopped proving it is alive: no heartbeat for {self.lease:.1f} s"


class TrajectoryBridge(ABC):
    """Mix into a bridge `Node` (before `Node` in the bases) to serve kalm_msgs/action/ExecuteTrajectory."""

    gate: OneTrajectoryAtATime
    lease: GoalLease
    _shutting_down: bool = False

    @abstractmethod
    def run_trajectory(self, goal_handle: Any, trajectory: JointTrajectoryData, gripper: np.ndarray) -> Outcome:
        """Check and execute one decoded trajectory; poll `stop_requested(goal_handle)` while moving (stop the arm
        and end as it says) and publish feedback on the goal. Raise or return an aborted Outcome to fail; the base
        sets the goal's state."""

    @abstractmethod
    def final_joint_state(self) -> Any | None:
        """The arm's latest sensor_msgs/JointState for the result, or None when none is known yet."""

    def serve_trajectories(self, action_name: str, callback_group: CallbackGroup | None = None) -> ActionServer:
        """Serve ExecuteTrajectory on `action_name` and watch its clients' heartbeats (declares `client_lease` and
        `heartbeat_wait`)."""
        self.lease = GoalLease(declare(self, "client_lease", 0.3, "s without a heartbeat from the goal's client "
                                       "before its motion is stopped; 0 = no lease (any client, e.g. ros2 action)"))
        self.heartbeat_wait = declare(self, "heartbeat_wait", 5.0, "s a goal waits for its client's first "
                                                                   "heartbeat before it is aborted, unmoved")
        self.heartbeat_topic = self.resolve_topic_name(heartbeat_topic(action_name))
        # On a companion node with an executor of its own: a heartbeat must not wait for a free thread of the
        # executor that runs the execute callback and the goal services (a late heartbeat reads as a dead client).
        receiver = sensor_node(self)
        receiver.create_subscription(UUID, self.heartbeat_topic, self.lease.heard, HEARTBEAT_QOS)
        if self.lease.lease > 0:
            receiver.create_timer(LEASE_TICK, self.lease.tick)
        self.gate = OneTrajectoryAtATime(self.get_logger())
        return ActionServer(self, ExecuteTrajectory, action_name, execute_callback=self._execute_goal,
                            goal_callback=self.gate.accept, cancel_callback=lambda _: CancelResponse.ACCEPT,
                            callback_group=callback_group or ReentrantCallbackGroup())

    def stop_requested(self, goal_handle: Any) -> Stop | None:
        """Why the running goal must stop now (cancelled, client lost, shutting down), or None to go on."""
        if goal_handle.is_cancel_requested:
            return Stop("canceled", "cancelled on request")
        if self._shutting_down:
            return Stop("aborted", "the bridge is shutting down")
        lost = self.lease.lost()
        return None if lost is None else Stop("aborted", lost)

    def stop_motions(self, timeout: float = SHUTDOWN_STOP) -> bool:
        """Stop the running goal, if any, for a shutdown and wait up to `timeout` s for it to end; whether it did.

        Called from `destroy_node`, after run_node has shut the executors down: this node is spun here meanwhile,
        so that the answers a stop waits for (a Franka controller's cancel answer) still arrive."""
        self._shutting_down = True
        if not hasattr(self, "gate"):
            return True
        executor = SingleThreadedExecutor(context=self.context)
        executor.add_node(self)
        deadline = time.monotonic() + timeout
        try:
            while not self.gate.running.acquire(blocking=False):
                if time.monotonic() > deadline:
                    self.get_logger().error(f"the running trajectory did not stop within {timeout:.1f} s")
                    return False
                executor.spin_once(timeout_sec=0.01)
            self.gate.running.release()
            return True
        finally:
            executor.remove_node(self)
            executor.shutdown(timeout_sec=0)

    def _execute_goal(self, goal_handle: Any) -> ExecuteTrajectory.Result:
        with self.gate.running:
            self.lease.start(bytes(goal_handle.goal_id.uuid))
            try:
                outcome = self._await_first_heartbeat(goal_handle)
                if outcome is None:
                    trajectory = joint_trajectory_to_data(goal_handle.request.trajectory)
                    gripper = np.asarray(goal_handle.request.gripper, dtype=float)
                    outcome = self.run_trajectory(goal_handle, trajectory, gripper)
            except MessageFormatError as exc:
                outcome = Outcome("aborted", f"invalid trajectory: {exc}")
            except Exception as exc:  # an execute callback that raises would abort the goal with no message
                outcome = Outcome("aborted", f"bridge error: {type(exc).__name__}: {exc}")
            finally:
                self.lease.end()
            return self._end_goal(goal_handle, outcome)

    def _await_first_heartbeat(self, goal_handle: Any) -> Outcome | None:
        """None once the goal's client has proved it is alive; else how the goal ends, before anything moved."""
        deadline = time.monotonic() + self.heartbeat_wait
        while not self.lease.started:
            stop = self.stop_requested(goal_handle)
            if stop is not None:
                return Outcome(stop.status, f"{stop.reason} before the motion started")
            if time.monotonic() > deadline:
                return Outcome("aborted", f"no heartbeat from the goal's client on {self.heartbeat_topic} within "
                                          f"{self.heartbeat_wait:.1f} s: nothing moved (send goals with "
                                          "kalm_runtime.action_client.ActionClient(..., heartbeat=True))")
            time.sleep(POLL)
        return None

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
