"""A service call that survives a lost first answer: the request is sent again while no answer has come.

Fast DDS (rmw_fastrtps 8, Jazzy) drops a response when the server has not yet matched the client's response
reader within 100 ms of answering ("client will not receive response", rmw_response.cpp); rclpy then discards the
error and the client waits for ever. A client that has just appeared, on 2 loaded cores, hits this: CI saw a planner
node answer every call but the first one of a freshly started client. Discovery completes soon after, so sending the
same request again gets its answer. Only for idempotent services (every KALM service is: detect the latest frame,
sample with a seed, check feasibility, reset to a seed); never for action goals, which would run twice.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

POLL = 0.01


def call_with_resend(client: Any, request: Any, timeout: float, resend_after: float,
                     stop: Callable[[], bool] = lambda: False) -> Any | None:
    """The first answer to `request` on an rclpy `client`, sending it again every `resend_after` s without one;
    None if none came within `timeout` s or `stop()` became true. Unanswered copies are forgotten, so a late
    answer to one of them is dropped by rclpy."""
    if resend_after <= 0:
        raise ValueError(f"resend_after must be positive, got {resend_after}")
    started = time.monotonic()
    futures = [client.call_async(request)]
    try:
        while True:
            answered = next((f for f in futures if f.done()), None)
            if answered is not None:
                return answered.result()
            now = time.monotonic()
            if now - started > timeout or stop():
                return None
            if now - started > resend_after * len(futures):
                futures.append(client.call_async(request))
            time.sleep(POLL)
    finally:
        for future in futures:
            if not future.done():
                client.remove_pending_request(future)
