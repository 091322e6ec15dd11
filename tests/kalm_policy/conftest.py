"""Policy tests train small networks: one torch thread, whatever the shell exported (two threads on shared cores
run several times slower)."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("KALM_TORCH_THREADS", "1")
        yield
