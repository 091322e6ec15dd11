"""Deliberate compute settings shared by every core that uses torch (leaf module: imports nothing of ours)."""

from __future__ import annotations

import contextlib
import os

DEFAULT_TORCH_THREADS = 2


def torch_threads() -> int:
    """Threads for torch: $KALM_TORCH_THREADS (scripts/env.sh sets 2, the test suite 1)."""
    value = os.environ.get("KALM_TORCH_THREADS", str(DEFAULT_TORCH_THREADS))
    try:
        threads = int(value)
    except ValueError:
        raise ValueError(f"KALM_TORCH_THREADS must be a whole number, got '{value}'") from None
    if threads < 1:
        raise ValueError(f"KALM_TORCH_THREADS must be >= 1, got {threads}")
    return threads


def configure_torch() -> None:
    """Call once before heavy torch work: fixes intra-op and inter-op thread counts."""
    import torch

    threads = torch_threads()
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    # Allowed only once per process, before parallel work starts; later calls raise and are harmless.
    with contextlib.suppress(RuntimeError):
        torch.set_num_interop_threads(1)
