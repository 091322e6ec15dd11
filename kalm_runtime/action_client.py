"""rclpy's ActionClient with the goal/cancel/result race fixed (ros2/rclpy#1123).

The race is present in the code of the pip wheel ros-jazzy-rclpy 7.1.6, which carries rclpy 7.1.5's action client;
apt's ros-jazzy-rclpy 7.1.6 includes the upstream fix (ros2/rclpy#1308), and the lock here is then redundant.

rclpy sends a request and only afterwards registers the future that its response completes. When an executor
spins in another thread (our MultiThreadedExecutor nodes always do), the response can be processed in between:
rclpy then logs "Ignoring unexpected goal response" and the future never completes. Here every send holds a lock
until its future is registered, and processing a response waits for that lock. Subclassing keeps rclpy's own
action client; the upstream fix (ros2/rclpy#1308) does the same with a lock.

`send_goal_and_wait` also copes with a goal response that never arrives: on 2 loaded cores a server can answer
before it has matched this client's response reader, and the answer is dropped (`kalm bench cell`'s distillation
in a fresh-clone `make test`: "no answer within 30 s" while its feedback reached 100%; in CI a rejection, which
brings no feedback at all). Feedback or a status message for the goal's id means the server accepted it. Without
any answer, the same request (the same goal id) is sent again every RESEND_AFTER s. A server turns down a repeat
of a goal it already holds, so a rejected repeat is settled by asking for that goal's result: the server answers
an unknown goal id at once, with STATUS_UNKNOWN. A goal whose first answer was lost and that the server now
accepts (a bridge that was busy then) runs, as it would have had the caller sent it again. Goal callbacks must
answer within RESEND_AFTER s (ours check their inputs and a lock). Only for rclpy servers, which turn a repeated
goal id down: rclcpp_action throws on one ("goal ID already exists"), so the Franka bridge's clients of
ros2_control and franka_gripper send once (send_goal_async).

`ActionClient(..., heartbeat=True)` proves this client alive to the server for as long as each of its goals runs:
a thread of its own (not the executor, which a busy node can hold up) publishes the goal's id
(unique_identifier_msgs/UUID) on `<action>/heartbeat` every HEARTBEAT_PERIOD s, from the send until the goal
ends or is turned down. A server with a lease (kalm_cell.bridge_common) stops the goal when the heartbeats stop:
a client killed with SIGKILL stays in the DDS graph for its lease (~20 s with Fast DDS); its heartbeats end at once.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable
from functools import partial
from typing import Any

from action_msgs.msg import GoalStatus
from rclpy.action import ActionClient as _RclpyActionClient
from rclpy.action.client import ClientGoalHandle
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from unique_identifier_msgs.msg import UUID

from kalm_runtime.service_call import first_answer

RESEND_AFTER = 2.0  # s without any answer before the same goal (or result) request goes out again
HEARTBEAT_PERIOD = 0.05  # s between heartbeats of a running goal (bridges' leases are several periods long)
HEARTBEAT_QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)  # a late heartbeat is worthless
TERMINAL = (GoalStatus.STATUS_SUCCEEDED, GoalStatus.STATUS_CANCELED, GoalStatus.STATUS_ABORTED)


def heartbeat_topic(action_name: str) -> str:
    """Where the clients of `action_name` prove they are alive (relative when the action name is)."""
    return f"{action_name.rstrip('/')}/heartbeat"


class ActionClient(_RclpyActionClient):
    def __init__(self, node, action_type, action_name: str, *args, heartbeat: bool = False, **kwargs):
        self._registration_lock = threading.Lock()
        self._awaited: dict[bytes, threading.Event] = {}  # goal ids whose status message means "accepted"
        # Before rclpy's __init__: it adds this client to the node's waitables, and a spinning executor may hand
        # it the (transient-local) status of earlier goals at once, which `execute` reads.
        self._heartbeat = _Heartbeat(node, heartbeat_topic(action_name)) if heartbeat else None
        super().__init__(node, action_type, action_name, *args, **kwargs)

    def send_goal_async(self, goal, feedback_callback=None, goal_uuid=None):
        first = False
        if self._heartbeat is not None:
            goal_uuid = goal_uuid or UUID(uuid=list(uuid.uuid4().bytes))
            first = bytes(goal_uuid.uuid) not in self._heartbeat.beating
            self._heartbeat.beat(goal_uuid)  # from before the request: the server may start the goal at once
        with self._registration_lock:
            future = super().send_goal_async(goal, feedback_callback, goal_uuid)
        if first:  # a repeat is turned down when the server holds the first request: send_goal_and_wait settles it
            future.add_done_callback(partial(self._on_goal_response, goal_uuid))
        return future

    def _on_goal_response(self, goal_uuid: UUID, future: Future) -> None:
        if future.cancelled() or future.exception() is not None or not future.result().accepted:
            self._heartbeat.end(goal_uuid)

    def end_heartbeat(self, goal_uuid: UUID) -> None:
        """Stop proving this client alive for a goal it has given up on (the server's lease then stops it)."""
        if self._heartbeat is not None:
            self._heartbeat.end(goal_uuid)

    def destroy(self) -> None:
        if self._heartbeat is not None:
            self._heartbeat.close()
        super().destroy()

    def _cancel_goal_async(self, goal_handle):
        with self._registration_lock:
            return super()._cancel_goal_async(goal_handle)

    def _get_result_async(self, goal_handle):
        with self._registration_lock:
            return super()._get_result_async(goal_handle)

    async def execute(self, taken_data):
        with self._registration_lock:  # a send in flight has registered its future once this is acquired
            pass
        for status in taken_data["status"].status_list if "status" in taken_data else ():
            heard = self._awaited.get(bytes(status.goal_info.goal_id.uuid))
            if heard is not None:
                heard.set()
            if self._heartbeat is not None and status.status in TERMINAL:
                self._heartbeat.end(status.goal_info.goal_id)
        return await super().execute(taken_data)

    def send_goal_and_wait(self, goal, timeout: float, feedback_callback=None) -> ClientGoalHandle | None:
        """The goal's handle once the server accepted it, None if it rejected it; TimeoutError when no answer
        (response, feedback or status) arrives within `timeout` s."""
        goal_id = UUID(uuid=list(uuid.uuid4().bytes))
        heard = self._awaited[bytes(goal_id.uuid)] = threading.Event()

        def on_feedback(message) -> None:
            heard.set()
            if feedback_callback is not None:
                feedback_callback(message)

        deadline = time.monotonic() + timeout
        try:
            answer = _first_answer(lambda: self.send_goal_async(goal, on_feedback, goal_id), heard, deadline)
            if answer is None:
                return self._accepted(goal_id)
            attempt, handle = answer
            if handle.accepted:
                return handle
            if attempt == 0:  # the first request's own answer
                return None
            # A repeat was turned down: the server took the first request (its id is taken) or turned both down.
            if self._server_holds(goal_id, heard, deadline):
                return self._accepted(goal_id)
            self.end_heartbeat(goal_id)
            return None
        except TimeoutError:
            self.end_heartbeat(goal_id)  # given up on: a server that took it after all stops it for want of them
            raise TimeoutError(f"{self._action_name}: no answer to the goal within {timeout:.0f} s") from None
        finally:
            del self._awaited[bytes(goal_id.uuid)]

    def _accepted(self, goal_id: UUID) -> ClientGoalHandle:
        return ClientGoalHandle(self, goal_id, self._action_type.Impl.SendGoalService.Response(accepted=True))

    def _server_holds(self, goal_id: UUID, heard: threading.Event, deadline: float) -> bool:
        """Whether the server holds goal `goal_id`: it answers a result request for an unknown id with
        STATUS_UNKNOWN at once, for a held one when the goal ends (its status or feedback may come first)."""
        probe = self._accepted(goal_id)
        answer = _first_answer(lambda: self._get_result_async(probe), heard, deadline)
        return answer is None or answer[1].status != GoalStatus.STATUS_UNKNOWN


class _Heartbeat:
    """Publishes the id of every goal in `beating` on `topic` every HEARTBEAT_PERIOD s, on a thread of its own."""

    def __init__(self, node, topic: str) -> None:
        self._publisher = node.create_publisher(UUID, topic, HEARTBEAT_QOS)
        self._beating: dict[bytes, UUID] = {}
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"kalm-heartbeat{topic.replace('/', '-')}",
                                        daemon=True)
        self._thread.start()

    def beat(self, goal_id: UUID) -> None:
        with self._lock:
            self._beating[bytes(goal_id.uuid)] = goal_id
        self._wake.set()

    def end(self, goal_id: UUID) -> None:
        with self._lock:
            self._beating.pop(bytes(goal_id.uuid), None)

    @property
    def beating(self) -> list[bytes]:
        with self._lock:
            return list(self._beating)

    def close(self) -> None:
        self._closed = True
        self._wake.set()
        self._thread.join(timeout=1.0)

    def _run(self) -> None:
        while not self._closed:
            with self._lock:
                goals = list(self._beating.values())
            for goal_id in goals:
                try:
                    self._publisher.publish(goal_id)
                except Exception:  # the node is being destroyed: its client goes with it
                    return
            self._wake.wait(HEARTBEAT_PERIOD if goals else None)
            self._wake.clear()


def _first_answer(send: Callable[[], Future], heard: threading.Event, deadline: float) -> tuple[int, Any] | None:
    """first_answer until `deadline` (time.monotonic), stopping once `heard` is set (then None); TimeoutError when
    neither came."""
    answer = first_answer(send, deadline - time.monotonic(), RESEND_AFTER, heard.is_set)
    if answer is None and not heard.is_set():
        raise TimeoutError
    return answer
