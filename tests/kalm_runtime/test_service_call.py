"""kalm_runtime.service_call.call_with_resend: a lost answer is asked for again, stale answers never leak."""

from __future__ import annotations

import threading
import time

import pytest

from kalm_runtime.service_call import call_with_resend


class _Future:
    def __init__(self, result=None, done: bool = False):
        self._result, self._done = result, done

    def done(self) -> bool:
        return self._done

    def result(self):
        return self._result


class _LosesFirstAnswers:
    """A client whose first `lost` requests are never answered (the Fast DDS drop), the rest at once."""

    def __init__(self, lost: int):
        self.lost, self.sent, self.removed = lost, [], []

    def call_async(self, request):
        future = _Future(f"answer to copy {len(self.sent)}", done=len(self.sent) >= self.lost)
        self.sent.append(future)
        return future

    def remove_pending_request(self, future) -> None:
        self.removed.append(future)


def test_a_lost_answer_is_asked_for_again_and_the_lost_copy_forgotten():
    client = _LosesFirstAnswers(lost=1)
    assert call_with_resend(client, "request", timeout=5.0, resend_after=0.05) == "answer to copy 1"
    assert len(client.sent) == 2 and client.removed == [client.sent[0]]


def test_no_answer_at_all_is_none_after_the_timeout():
    client = _LosesFirstAnswers(lost=10**6)
    started = time.monotonic()
    assert call_with_resend(client, "request", timeout=0.3, resend_after=0.1) is None
    assert time.monotonic() - started >= 0.3
    assert 2 <= len(client.sent) <= 4 and client.removed == client.sent


def test_stop_ends_the_wait():
    client = _LosesFirstAnswers(lost=10**6)
    started = time.monotonic()
    assert call_with_resend(client, "request", timeout=30.0, resend_after=10.0, stop=lambda: True) is None
    assert time.monotonic() - started < 5.0


def test_a_non_positive_resend_interval_is_refused():
    with pytest.raises(ValueError, match="resend_after must be positive"):
        call_with_resend(_LosesFirstAnswers(lost=0), "request", timeout=1.0, resend_after=0.0)


def test_over_rclpy_a_slow_answer_is_used_and_the_copies_answers_are_dropped(ros):
    """A real service whose first answer comes only after the request was sent again: the caller gets that
    answer, and its next call gets its own answer, not one to a copy of the first request."""
    import rclpy
    from std_srvs.srv import Trigger

    served: list[int] = []
    resent = threading.Event()

    def serve(_request, response):
        served.append(len(served) + 1)
        if served[-1] == 1:
            assert resent.wait(timeout=20.0), "the request was not sent again"
        response.success, response.message = True, f"answer {served[-1]}"
        return response

    server = rclpy.create_node("resend_test_server", context=ros.context)
    try:
        server.create_service(Trigger, "/resend_test/trigger", serve)
        ros.executor.add_node(server)
        client = ros.node.create_client(Trigger, "/resend_test/trigger")
        assert client.wait_for_service(timeout_sec=10.0)
        sends = []
        send = client.call_async

        def counted(request):
            sends.append(request)
            if len(sends) >= 2:
                resent.set()
            return send(request)

        client.call_async = counted
        first = call_with_resend(client, Trigger.Request(), timeout=30.0, resend_after=0.2)
        assert first is not None and first.message == "answer 1" and len(sends) >= 2
        second = call_with_resend(client, Trigger.Request(), timeout=30.0, resend_after=30.0)
        assert second is not None and second.message == f"answer {len(sends)}"  # the copies were answered first
    finally:
        ros.executor.remove_node(server)
        server.destroy_node()
