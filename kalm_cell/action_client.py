"""rclpy's ActionClient with the goal/cancel/result race fixed (ros2/rclpy#1123, still present in rclpy 7.1.6).

rclpy sends a request and only afterwards registers the future that its response completes. When an executor
spins in another thread (our MultiThreadedExecutor nodes always do), the response can be processed in between:
rclpy then logs "Ignoring unexpected goal response" and the future never completes. Here every send holds a lock
until its future is registered, and processing a response waits for that lock. Subclassing keeps rclpy's own
action client; the upstream fix (ros2/rclpy#1308) does the same with a lock.
"""

from __future__ import annotations

import threading

from rclpy.action import ActionClient as _RclpyActionClient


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
