"""In-process rclpy harness for tests (fixture `ros`) and a polling helper."""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import pytest

from kalm_runtime.node_runtime import SpinThread, wait_for  # noqa: F401  (wait_for: the tests' poll)


class RosHarness:
    """An rclpy context + node spun on a background executor, torn down in the order that does not abort."""

    def __init__(self, name: str, domain_id: int | None = None):
        import rclpy
        from rclpy.executors import MultiThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = MultiThreadedExecutor(num_threads=2, context=self.context)
        self.executor.add_node(self.node)
        self._spinner = SpinThread(self.executor, "kalm-test-spin").start()

    def action_client(self, action_type, name: str, heartbeat: bool = False):
        """One client per action name: several clients of one action in one node steal each other's answers.
        `heartbeat`: proves this client alive for its goals (a bridge's ExecuteTrajectory needs it)."""
        from kalm_runtime.action_client import ActionClient

        clients = self.__dict__.setdefault("_action_clients", {})
        if name not in clients:
            clients[name] = ActionClient(self.node, action_type, name, heartbeat=heartbeat)
        return clients[name]

    def call(self, service_type, name: str, request, timeout: float = 30.0, appear_timeout: float | None = None):
        """Call an idempotent service and wait for its answer (fails the test if none comes); the service may
        take `appear_timeout` s (default `timeout`) to appear, e.g. a node process still starting. A request
        is sent again after a third of `timeout` without an answer (kalm_runtime.service_call: Fast DDS can drop the
        answer to a client it has just discovered)."""
        from kalm_runtime.service_call import call_with_resend

        clients = self.__dict__.setdefault("_service_clients", {})
        if name not in clients:
            clients[name] = self.node.create_client(service_type, name)
        appear = timeout if appear_timeout is None else appear_timeout
        assert clients[name].wait_for_service(timeout_sec=appear), f"service {name} did not appear"
        response = call_with_resend(clients[name], request, timeout, resend_after=timeout / 3)
        assert response is not None, f"service {name} did not answer within {timeout} s"
        return response

    def close(self) -> None:
        import rclpy

        self._spinner.stop()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)
        if self._spinner.error is not None:
            raise self._spinner.error


@pytest.fixture
def ros() -> Iterator[RosHarness]:
    harness = RosHarness("kalm_test_client")
    yield harness
    harness.close()


_next_domain = [0]


def domain_is_quiet(domain: int, listen: float = 1.0) -> bool:
    """Whether no other ROS node shows up in `domain` within `listen` s (another test run on this host, whose
    camera or skill servers would answer ours)."""
    import time

    probe = RosHarness("kalm_domain_probe", domain_id=domain)
    try:
        time.sleep(listen)
        return not [name for name, _ in probe.node.get_node_names_and_namespaces() if name != "kalm_domain_probe"]
    finally:
        probe.close()


def xdist_worker() -> tuple[int, int]:
    """(this worker's index, the number of workers) under pytest-xdist; (0, 1) in a plain pytest run."""
    import os

    name = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    return int(name.removeprefix("gw") or 0), int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))


def own_domains(start: int) -> Iterator[int]:
    """Domains 1..100 from `start` on (wrapping), only those of this xdist worker's residue class: two workers
    of one run never probe (and then both take) the same domain at the same moment."""
    index, count = xdist_worker()
    mine = [domain for domain in range(1, 101) if (domain - 1) % count == index]
    later = [domain for domain in mine if domain >= start]
    yield from later + mine[: len(mine) - len(later)]


def quiet_domain(start: int, tries: int = 20) -> int:
    """The first of this worker's domains from `start` on (1..100, wrapping) with no other node in it."""
    for domain in itertools.islice(own_domains(start), tries):
        if domain_is_quiet(domain):
            return domain
    raise RuntimeError(f"{tries} ROS domains from {start} on (mod 100) all hold other nodes")


@pytest.fixture(scope="module")
def graph_domain() -> int:
    """A quiet DDS domain of the module's own: its server processes never meet another module's (or their
    lingering discovery entries after shutdown), nor another test run's or another xdist worker's. Pass it to
    `start_process(..., domain_id=graph_domain)`."""
    import os

    base = int(os.environ["ROS_DOMAIN_ID"])
    _next_domain[0] += 1
    domain = quiet_domain((base + _next_domain[0]) % 100 + 1)
    _next_domain[0] = (domain - base - 1) % 100
    return domain


@pytest.fixture(scope="module")
def ros_module(graph_domain: int) -> Iterator[RosHarness]:
    """One client node for a whole module of graph tests, in the module's domain: its action clients and
    subscriptions live as long as the module's server processes."""
    harness = RosHarness("kalm_test_module_client", domain_id=graph_domain)
    yield harness
    harness.close()


class FakeGoalHandle:
    """What an execute callback uses of an rclpy ServerGoalHandle, for calling one without a graph."""

    def __init__(self, request) -> None:
        self.request = request
        self.is_cancel_requested = False
        self.ended = ""

    def publish_feedback(self, _feedback) -> None:
        pass

    def abort(self) -> None:
        self.ended = "aborted"

    def succeed(self) -> None:
        self.ended = "succeeded"

    def canceled(self) -> None:
        self.ended = "canceled"
