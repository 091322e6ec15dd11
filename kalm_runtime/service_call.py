"""A service call that survives a lost first answer: the request is sent again while no answer has come.

Fast DDS (rmw_fastrtps 8, Jazzy) drops a response when the server has not yet matched the client's response
reader within 100 ms of answering ("client will not receive response", rmw_response.cpp); rclpy then discards the
error and the client waits for ever. A client that has just appeared, on 2 loaded cores, hits this: CI saw a planner
node answer every call but the first one of a freshly started client. Discovery completes soon after, so sending the
same request again gets its answer. Only for idempotent requests: every KALM service is one (detect the latest
frame, sample with a seed, check feasibility, reset to a seed), and so is an action goal sent again with its own goal
id (kalm_runtime.action_client; the server turns the repeat down).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from rclpy.task import Future

POLL = 0.01


def call_with_resend(client: Any, request: Any, timeout: float, resend_after: float,
                     stop: Callable[[], bool] = lambda: False) -> Any | None:
    """The first answer to `request` on an rclpy `client`, sending it again every `resend_after` s without one;
    None if none came within `timeout` s or `stop()` became true. Unanswered copies are forgotten, so a late
    answer to one of them is dropped by rclpy."""
    answer = first_answer(lambda: client.call_async(request), timeout, resend_after, stop,
                          forget=client.remove_pending_request)
    return None if answer is None else answer[1]


def first_answer(send: Callable[[], Future], timeout: float, resend_after: float,
                 stop: Callable[[], bool] = lambda: False,
                 forget: Callable[[Future], None] | None = None) -> tuple[int, Any] | None:
    """(attempt, answer) for the first answered of the requests `send()` makes, one more every `resend_after` s
    without an answer; None if none came within `timeout` s or `stop()` became true. `forget` is given each
    unanswered request's future at the end."""
    if resend_after <= 0:
        raise ValueError(f"resend_after must be positive, got {resend_after}")
    started = time.monotonic()
    futures = [send()]
    try:
        while True:
            answered = next((attempt for attempt, f in enumerate(futures) if f.done()), None)
            if answered is not None:
                return answered, futures[answered].result()
            now = time.monotonic()
            if now - started > timeout or stop():
                return None
            if now - started > resend_after * len(futures):
                futures.append(send())
            time.sleep(POLL)
    finally:
        for future in futures if forget is not None else ():
            if not future.done():
                forget(future)
