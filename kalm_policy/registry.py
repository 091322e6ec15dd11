"""Trajectory policies by name: what `kalm train --policy`, the policy node and the benchmarks choose from.

Adding a policy: a module with a `TrajectoryPolicy` subclass (kalm_policy/base.py) and its class in `POLICIES`.
"""

from __future__ import annotations

from pathlib import Path

from kalm_policy.base import TrajectoryPolicy, policy_type, read_checkpoint, resolve_checkpoint
from kalm_policy.config import PolicyConfig, PolicyError
from kalm_policy.diffuser import DiffusionPolicy
from kalm_policy.replay import ReplayPolicy

POLICIES: dict[str, type[TrajectoryPolicy]] = {cls.name: cls for cls in (DiffusionPolicy, ReplayPolicy)}
DEFAULT_POLICY = DiffusionPolicy.name


def policy_class(name: str, source: Path | str | None = None) -> type[TrajectoryPolicy]:
    """The policy registered as `name`; a PolicyError naming `source` (e.g. the checkpoint) and the known ones."""
    if name not in POLICIES:
        where = f"{source}: " if source is not None else ""
        raise PolicyError(f"{where}unknown policy type '{name}' (known: {', '.join(POLICIES)})")
    return POLICIES[name]


def load_policy(path: Path, expected: PolicyConfig | None = None) -> TrajectoryPolicy:
    """The policy in a checkpoint file (or a skill directory's), of whichever type it names."""
    path = resolve_checkpoint(path)
    payload = read_checkpoint(path)
    return policy_class(policy_type(payload), path).from_checkpoint(payload, path, expected)
