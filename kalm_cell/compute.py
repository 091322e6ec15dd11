"""Deliberate compute settings: torch's threads, and numpy / scipy's BLAS threads (leaf module: imports nothing
of ours)."""

from __future__ import annotations

import contextlib
import os

DEFAULT_TORCH_THREADS = 2
DEFAULT_BLAS_THREADS = 1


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
    """Threads for torch: $KALM_TORCH_THREADS (scripts/env.sh sets 2, the test suite 1)."""
    return _threads("KALM_TORCH_THREADS", DEFAULT_TORCH_THREADS)


def blas_threads() -> int:
    """Threads for numpy's and scipy's BLAS (OpenBLAS): $KALM_BLAS_THREADS, default 1."""
    return _threads("KALM_BLAS_THREADS", DEFAULT_BLAS_THREADS)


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
