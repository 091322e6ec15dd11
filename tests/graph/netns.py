"""The two-host rig as a pytest fixture: two network namespaces joined by a veth pair (benchmarks.two_hosts
`TwoHosts`), removed when the module's tests end, also when one fails or the run is interrupted; a rig left by a
killed run is removed before the next one starts. A machine where the namespaces cannot be made fails the tests
that need them, with `ip`'s reason: CI runs as root, and a skipped rig would hide that nothing crossed a link."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from benchmarks.two_hosts import RigError, TwoHosts


def make_rig(domain: int) -> TwoHosts:
    """A created rig, or the test fails saying why none could be made."""
    try:
        return TwoHosts(domain).create()
    except (RigError, OSError) as error:
        pytest.fail(f"cannot make the two-host rig (network namespaces need root and `ip`): {error}")


@pytest.fixture(scope="module")
def two_hosts(graph_domain: int) -> Iterator[TwoHosts]:
    """A fresh rig in the module's DDS domain (its processes get it, SUBNET discovery and UDP only)."""
    rig = make_rig(graph_domain)
    try:
        yield rig
    finally:
        rig.remove()
