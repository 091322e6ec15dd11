"""The Meta-World benchmark test trains small networks: one torch thread, as in tests/kalm_policy."""

from tests.kalm_policy.conftest import _one_torch_thread  # noqa: F401  (autouse fixture)
