"""The goal lease's verdict (kalm_cell.bridge_common.GoalLease), on a simulated clock: a dead client is found
within lease + confirm + one tick; a stall of the bridge itself, after which queued heartbeats arrive, is not."""

from __future__ import annotations

from unique_identifier_msgs.msg import UUID

from kalm_cell.bridge_common import GoalLease

GOAL = UUID(uuid=list(range(16)))
OTHER = UUID(uuid=list(range(1, 17)))
TICK, BEAT = 0.02, 0.05


def run(lease: GoalLease, until: float, beats_until: float, stall: tuple[float, float] | None = None) -> float | None:
    """Drive `lease` on a clock of TICK steps with heartbeats every BEAT s up to `beats_until`; during `stall`
    (start, end) neither ticks nor heartbeats are taken, and at its end the queued heartbeat arrives just after
    the first tick. The time the lease was found lost, or None."""
    lease.start(bytes(GOAL.uuid))
    next_beat, now, queued = 0.0, 0.0, False
    while now <= until:
        stalled = stall is not None and stall[0] <= now < stall[1]
        if next_beat <= now and next_beat <= beats_until:
            next_beat += BEAT
            if stalled:
                queued = True
            else:
                lease.heard(GOAL, now)
        if not stalled:
            lease.tick(now)
            if queued:
                lease.heard(GOAL, now)
                queued = False
            if lease.lost() is not None:
                return now
        now = round(now + TICK, 6)
    return None


def test_a_client_that_stops_beating_loses_its_lease_within_lease_confirm_and_a_tick():
    lease = GoalLease(0.3, confirm=0.05)
    lost_at = run(lease, until=3.0, beats_until=1.0)
    assert lost_at is not None and 1.0 + 0.3 < lost_at <= 1.0 + 0.3 + 0.05 + 2 * TICK
    assert "no heartbeat for 0.3 s" in lease.lost()


def test_a_stall_of_the_bridge_longer_than_the_lease_does_not_stop_a_live_client():
    assert run(GoalLease(0.3, confirm=0.05), until=3.0, beats_until=3.0, stall=(1.0, 1.8)) is None


def test_heartbeats_of_another_goal_do_not_hold_the_lease():
    lease = GoalLease(0.3)
    lease.start(bytes(GOAL.uuid))
    lease.heard(GOAL, 0.0)
    for step in range(1, 40):
        lease.heard(OTHER, step * BEAT)
        lease.tick(step * BEAT)
    assert lease.lost() is not None


def test_without_a_lease_nothing_is_ever_lost_and_the_goal_starts_at_once():
    lease = GoalLease(0.0)
    lease.start(bytes(GOAL.uuid))
    assert lease.started
    lease.tick(100.0)
    assert lease.lost() is None


def test_a_new_goal_starts_with_a_fresh_lease():
    lease = GoalLease(0.3)
    assert run(lease, until=3.0, beats_until=0.5) is not None
    lease.end()
    lease.start(bytes(GOAL.uuid))
    assert not lease.started and lease.lost() is None
