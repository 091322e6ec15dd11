"""Policy tests train small networks: one torch thread (two threads on shared cores run several times slower;
scripts/env.sh exports KALM_TORCH_THREADS=2, which the suite-wide setdefault does not override)."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("KALM_TORCH_THREADS", "1")
        yield
