"""rclpy's ActionClient with the goal/cancel/result race fixed (ros2/rclpy#1123, still present in rclpy 7.1.6).

rclpy sends a request and only afterwards registers the future that its response completes. When an executor
spins in another thread (our MultiThreadedExecutor nodes always do), the response can be processed in between:
rclpy then logs "Ignoring unexpected goal response" and the future never completes. Here every send holds a lock
until its future is registered, and processing a response waits for that lock. Subclassing keeps rclpy's own
action client; the upstream fix (ros2/rclpy#1308) does the same with a lock.

`send_goal_and_wait` also copes with a goal response that never arrives although the server took the goal: on 2
loaded cores the server answered before it had matched this client's response reader, ran the goal, and only its
feedback got here (`kalm bench cell`'s distillation in a fresh-clone `make test`: "no answer within 30 s" while its
feedback reached 100%). Feedback for this goal's id means the server accepted it.
"""

from __future__ import annotations

import threading
import time
import uuid

from rclpy.action import ActionClient as _RclpyActionClient
from rclpy.action.client import ClientGoalHandle
from unique_identifier_msgs.msg import UUID

POLL = 0.02


class ActionClient(_RclpyActionClient):
    def __init__(self, *args, **kwargs):
        self._registration_lock = threading.Lock()
        super().__init__(*args, **kwargs)

    def send_goal_async(self, goal, feedback_callback=None, goal_uuid=None):
        with self._registration_lock:
            return super().send_goal_async(goal, feedback_callback, goal_uuid)

    def _cancel_goal_async(self, goal_handle):
        with self._registration_lock:
            return super()._cancel_goal_async(goal_handle)

    def _get_result_async(self, goal_handle):
        with self._registration_lock:
            return super()._get_result_async(goal_handle)

    async def execute(self, taken_data):
        with self._registration_lock:  # a send in flight has registered its future once this is acquired
            pass
        return await super().execute(taken_data)

    def send_goal_and_wait(self, goal, timeout: float, feedback_callback=None) -> ClientGoalHandle | None:
        """The goal's handle once the server accepted it, None if it rejected it; TimeoutError when neither its
        response nor its feedback arrives within `timeout` s. Without a response, the goal's first feedback stands
        for its acceptance (its result is asked for as usual)."""
        goal_id = UUID(uuid=list(uuid.uuid4().bytes))
        heard = threading.Event()

        def on_feedback(message) -> None:
            heard.set()
            if feedback_callback is not None:
                feedback_callback(message)

        future = self.send_goal_async(goal, on_feedback, goal_id)
        deadline = time.monotonic() + timeout
        while not future.done():
            if heard.is_set():
                return ClientGoalHandle(self, goal_id, self._action_type.Impl.SendGoalService.Response(accepted=True))
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self._action_name}: no answer to the goal within {timeout:.0f} s")
            time.sleep(POLL)
        handle = future.result()
        return handle if handle.accepted else None
