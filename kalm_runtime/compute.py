"""Deliberate compute settings: torch's threads, and numpy / scipy's BLAS threads (leaf module: imports nothing
of ours)."""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

DEFAULT_TORCH_THREADS = 1
DEFAULT_BLAS_THREADS = 1
DEFAULT_PERCEPTION_THREADS = 2

Item = TypeVar("Item")
Result = TypeVar("Result")


def _threads(variable: str, default: int) -> int:
    value = os.environ.get(variable, str(default))
    try:
        threads = int(value)
    except ValueError:
        raise ValueError(f"{variable} must be a whole number, got '{value}'") from None
    if threads < 1:
        raise ValueError(f"{variable} must be >= 1, got {threads}")
    return threads


def torch_threads() -> int:
    """Threads for torch: $KALM_TORCH_THREADS, default 1 (benchmarks/thread_ab.py: beside other work two threads
    with OpenMP's default spinning ran training 4-10x and sampling up to 20x slower; one thread was the fastest
    or within noise of two passive ones)."""
    return _threads("KALM_TORCH_THREADS", DEFAULT_TORCH_THREADS)


def blas_threads() -> int:
    """Threads for numpy's and scipy's BLAS (OpenBLAS): $KALM_BLAS_THREADS, default 1."""
    return _threads("KALM_BLAS_THREADS", DEFAULT_BLAS_THREADS)


def perception_threads() -> int:
    """Threads for perception's independent searches (`parallel_map`): $KALM_PERCEPTION_THREADS, default 2."""
    return _threads("KALM_PERCEPTION_THREADS", DEFAULT_PERCEPTION_THREADS)


_pool: tuple[ThreadPoolExecutor, int] | None = None  # the pool and its thread count
_pool_lock = threading.Lock()
_in_worker = threading.local()


def _mark_worker() -> None:
    _in_worker.active = True


def parallel_map(function: Callable[[Item], Result], items: Iterable[Item]) -> list[Result]:
    """[function(item) for item in items], the items shared among `perception_threads()` threads, the results in
    the items' order. numpy's array work releases Python's lock, so independent searches (grid chunks,
    hypotheses, turns) share both cores: a chunk of placements scored in 35 ms on two threads against 76 ms on
    one. (Open3D's ICP spreads each call over the cores itself, and its parallel sums round differently from run
    to run in the last bit, on any thread.) Serial with one thread, for a single item, and inside a worker (a
    nested call would wait on the workers it runs on). The error of the first item (in order) that fails is
    raised here."""
    items = list(items)
    threads = perception_threads()
    if threads == 1 or len(items) < 2 or getattr(_in_worker, "active", False):
        return [function(item) for item in items]
    global _pool
    with _pool_lock:
        if _pool is None or _pool[1] != threads:
            if _pool is not None:
                _pool[0].shutdown(wait=False)
            _pool = ThreadPoolExecutor(threads, thread_name_prefix="kalm-perception", initializer=_mark_worker), \
                threads
        pool = _pool[0]
    return list(pool.map(function, items))


DEVICES = ("auto", "cpu", "cuda")


def torch_device(requested: str | None = None):
    """The torch device for the policy's training and sampling: `requested`, else $KALM_DEVICE, else "auto" (CUDA
    when torch sees a GPU, the CPU otherwise; "cuda:1" picks a GPU). Asking for CUDA where torch has none is a
    ValueError naming the setting, not a silent fall-back to the CPU."""
    import torch

    name = (requested or os.environ.get("KALM_DEVICE") or "auto").strip()
    source = "device" if requested else "KALM_DEVICE"
    kind = name.split(":", 1)[0]
    if kind not in DEVICES or (kind != "cuda" and ":" in name):
        raise ValueError(f"{source} must be one of {', '.join(DEVICES)} (or cuda:N), got '{name}'")
    if kind == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if kind == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{source} is '{name}' but torch {torch.__version__} sees no CUDA GPU here (a CPU-only "
                         "build or no driver): use 'auto' or 'cpu'")
    return torch.device(name)


def configure_blas() -> None:
    """BLAS threads: `blas_threads()` for the BLAS libraries already loaded (threadpoolctl) and, through
    OPENBLAS_NUM_THREADS, for those loaded later and for child processes (the nodes `kalm launch` starts).

    Our products are small: point clouds by a 3 x 3 rotation, a few hundred placements of a 1 cm cloud. OpenBLAS
    splits each over both cores, and on shared cores the hand-off costs more than the product: two threads made a
    cell detection 118 ms slower beside other jobs, and were no faster on free cores (`cell_detection.py --against
    blas_threads=2`, docs/benchmarks.md). One thread gives the same bits."""
    from threadpoolctl import threadpool_limits

    threads = blas_threads()
    os.environ["OPENBLAS_NUM_THREADS"] = str(threads)
    threadpool_limits(limits=threads, user_api="blas")


def configure_torch() -> None:
    """Call once before heavy torch work: fixes intra-op and inter-op thread counts (and BLAS's,
    `configure_blas`)."""
    import torch

    configure_blas()

    threads = torch_threads()
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    # Allowed only once per process, before parallel work starts; later calls raise and are harmless.
    with contextlib.suppress(RuntimeError):
        torch.set_num_interop_threads(1)
