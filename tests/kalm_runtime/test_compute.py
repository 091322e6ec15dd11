"""Deliberate thread counts: BLAS (numpy, scipy) and torch."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from kalm_runtime.compute import blas_threads, configure_blas, torch_threads


def test_configure_blas_sets_every_loaded_blas_and_what_loads_later(monkeypatch):
    """numpy and scipy bring one OpenBLAS each: both run on $KALM_BLAS_THREADS threads, and a process started
    afterwards (a launched node) inherits the setting through OPENBLAS_NUM_THREADS."""
    script = ("import numpy, scipy.linalg, threadpoolctl; from kalm_runtime.compute import configure_blas; "
              "configure_blas(); import os; "
              "print(sorted({i['num_threads'] for i in threadpoolctl.threadpool_info() if i['user_api'] == 'blas'}), "
              "os.environ['OPENBLAS_NUM_THREADS'])")
    for threads in ("1", "2"):
        env = {**os.environ, "KALM_BLAS_THREADS": threads}
        env.pop("OPENBLAS_NUM_THREADS", None)
        out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
        assert out.stdout.split() == [f"[{threads}]", threads]
    child = ("import numpy, threadpoolctl; "
             "print({i['num_threads'] for i in threadpoolctl.threadpool_info() if i['user_api'] == 'blas'})")
    monkeypatch.setenv("KALM_BLAS_THREADS", "1")
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    configure_blas()  # this test process: already 1 by default; sets the variable children inherit
    assert subprocess.run([sys.executable, "-c", child], capture_output=True, text=True,
                          check=True).stdout.strip() == "{1}"


@pytest.mark.parametrize(("value", "message"), [("two", "KALM_BLAS_THREADS must be a whole number, got 'two'"),
                                                ("0", "KALM_BLAS_THREADS must be >= 1, got 0")])
def test_a_bad_thread_count_is_a_clear_error(monkeypatch, value, message):
    monkeypatch.setenv("KALM_BLAS_THREADS", value)
    with pytest.raises(ValueError, match=message):
        blas_threads()
    monkeypatch.setenv("KALM_TORCH_THREADS", value)
    with pytest.raises(ValueError, match=message.replace("BLAS", "TORCH")):
        torch_threads()


def test_one_blas_thread_gives_the_same_bits():
    """What `configure_blas` changes is speed only: the point transforms and the scorer's batched float32 products
    come out bit for bit as on two threads."""
    import numpy as np
    from threadpoolctl import threadpool_limits

    from kalm_perception.geometry import transform_points

    rng = np.random.default_rng(0)
    points, T = rng.normal(size=(200_000, 3)), np.eye(4)
    T[:3, :3], T[:3, 3] = np.linalg.qr(rng.normal(size=(3, 3)))[0], rng.normal(size=3)
    rotations = rng.normal(size=(64, 3, 3)).astype(np.float32)
    products = {}
    for threads in (1, 2):
        with threadpool_limits(limits=threads, user_api="blas"):
            products[threads] = (transform_points(T, points), points.astype(np.float32) @ rotations.transpose(0, 2, 1))
    assert all(np.array_equal(a, b) for a, b in zip(products[1], products[2], strict=True))


def test_parallel_map_keeps_the_order_and_runs_on_the_configured_threads(monkeypatch):
    import threading

    from kalm_runtime.compute import parallel_map

    def named(item: int) -> tuple[int, str]:
        return item * item, threading.current_thread().name

    monkeypatch.setenv("KALM_PERCEPTION_THREADS", "2")
    results = parallel_map(named, range(8))
    assert [square for square, _ in results] == [k * k for k in range(8)]
    assert all(name.startswith("kalm-perception") for _, name in results)
    monkeypatch.setenv("KALM_PERCEPTION_THREADS", "1")
    assert {name for _, name in parallel_map(named, range(8))} == {threading.current_thread().name}


def test_parallel_map_runs_a_nested_call_in_its_worker_and_raises_the_first_error(monkeypatch):
    """A call from inside a worker runs there, serially: on the pool it would wait for the workers it occupies."""
    import threading

    from kalm_runtime.compute import parallel_map

    monkeypatch.setenv("KALM_PERCEPTION_THREADS", "2")

    def inner_threads(_item: int) -> set[str]:
        here = threading.current_thread().name
        return {name for name in parallel_map(lambda _k: threading.current_thread().name, range(4))} | {here}

    assert all(len(names) == 1 for names in parallel_map(inner_threads, range(4)))

    def fails_on_odd(item: int) -> int:
        if item % 2:
            raise ValueError(f"item {item}")
        return item

    with pytest.raises(ValueError, match="item 1"):
        parallel_map(fails_on_odd, range(6))


def test_a_bad_perception_thread_count_is_a_clear_error(monkeypatch):
    from kalm_runtime.compute import parallel_map

    monkeypatch.setenv("KALM_PERCEPTION_THREADS", "0")
    with pytest.raises(ValueError, match="KALM_PERCEPTION_THREADS must be >= 1, got 0"):
        parallel_map(abs, [-1, -2])


@pytest.mark.parametrize(("requested", "environment", "cuda", "expected"), [
    (None, None, False, "cpu"),  # auto, no GPU
    (None, None, True, "cuda"),  # auto with one
    ("auto", "cpu", True, "cuda"),  # the argument wins over $KALM_DEVICE
    (None, "cpu", True, "cpu"),  # $KALM_DEVICE when no argument
    ("cuda:1", None, True, "cuda:1"),
])
def test_the_torch_device_is_cuda_when_present_unless_asked_otherwise(monkeypatch, requested, environment, cuda,
                                                                      expected):
    import torch

    from kalm_runtime.compute import torch_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    if environment is None:
        monkeypatch.delenv("KALM_DEVICE", raising=False)
    else:
        monkeypatch.setenv("KALM_DEVICE", environment)
    assert torch_device(requested) == torch.device(expected)


@pytest.mark.parametrize(("requested", "environment", "message"), [
    ("cuda", None, "device is 'cuda' but torch .* sees no CUDA GPU here .*: use 'auto' or 'cpu'"),
    (None, "cuda:0", "KALM_DEVICE is 'cuda:0' but torch"),
    ("gpu", None, r"device must be one of auto, cpu, cuda \(or cuda:N\), got 'gpu'"),
    ("cpu:1", None, "got 'cpu:1'"),
])
def test_a_device_torch_cannot_use_is_a_clear_error(monkeypatch, requested, environment, message):
    import torch

    from kalm_runtime.compute import torch_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.delenv("KALM_DEVICE", raising=False)
    if environment is not None:
        monkeypatch.setenv("KALM_DEVICE", environment)
    with pytest.raises(ValueError, match=message):
        torch_device(requested)
