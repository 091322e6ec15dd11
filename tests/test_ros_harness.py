"""The suite's DDS domains under pytest-xdist: each worker probes and takes only domains of its own."""

from __future__ import annotations

import pytest

from tests.ros_harness import own_domains, xdist_worker


@pytest.mark.parametrize("workers", [1, 2, 3, 4, 7])
@pytest.mark.parametrize("start", [1, 37, 99, 100])
def test_workers_of_one_run_never_share_a_domain(monkeypatch, workers, start):
    seen: dict[int, int] = {}
    for index in range(workers):
        monkeypatch.setenv("PYTEST_XDIST_WORKER", f"gw{index}")
        monkeypatch.setenv("PYTEST_XDIST_WORKER_COUNT", str(workers))
        assert xdist_worker() == (index, workers)
        domains = list(own_domains(start))
        assert all(1 <= d <= 100 for d in domains) and len(set(domains)) == len(domains)
        assert domains[0] >= start or all(d < start for d in domains)  # from `start` on, wrapping once
        for domain in domains:
            assert seen.setdefault(domain, index) == index, f"domain {domain} given to two workers"
    assert len(seen) == 100  # together they still cover every domain


def test_a_plain_run_is_one_worker_with_every_domain(monkeypatch):
    monkeypatch.delenv("PYTEST_XDIST_WORKER", raising=False)
    monkeypatch.delenv("PYTEST_XDIST_WORKER_COUNT", raising=False)
    assert xdist_worker() == (0, 1)
    assert list(own_domains(42)) == [*range(42, 101), *range(1, 42)]
