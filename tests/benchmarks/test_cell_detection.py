"""The cell detection benchmark's CPU steal: the share of the cores' ticks the hypervisor gave away."""

from __future__ import annotations

import math

import numpy as np

from benchmarks.cell_detection import cpu_ticks, steal_fraction


def test_steal_is_the_stolen_share_of_all_ticks_between_two_readings():
    before = np.array([100, 0, 20, 500, 0, 0, 0, 10])
    after = np.array([160, 0, 30, 520, 0, 0, 0, 20])  # 100 ticks later, 10 of them stolen
    assert steal_fraction(before, after) == 0.1


def test_steal_is_unknown_without_readings_or_ticks():
    ticks = np.arange(8)
    assert math.isnan(steal_fraction(None, ticks))
    assert math.isnan(steal_fraction(ticks, ticks))


def test_this_linux_machine_reports_its_ticks():
    first = cpu_ticks()
    assert first is not None and first.shape == (8,) and first.sum() > 0
    assert np.all(cpu_ticks() >= first)
