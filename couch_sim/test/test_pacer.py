"""The plant node's pacing: steps on a fixed grid, caught up when late, with or without the
active wait before each deadline."""

from __future__ import annotations

import time

import pytest

from couch_sim.plant.node import BUSY_WAIT_S, Pacer


@pytest.mark.parametrize('busy_wait_ns', [0, int(BUSY_WAIT_S * 1e9)])
def test_steps_land_on_the_grid_and_late_ones_are_caught_up(busy_wait_ns: int) -> None:
    pacer = Pacer(1_000_000, busy_wait_ns=busy_wait_ns)
    waits = 0
    while pacer.steps < 50:
        pacer.steps += pacer.wait()  # more than one when this process was held up
        waits += 1
        # Never ahead of the grid: a step starts at or after its deadline.
        assert time.monotonic_ns() >= pacer.start_ns + pacer.steps * pacer.period_ns
    late_before = pacer.late_steps
    time.sleep(0.02)  # 20 periods late, as after a pause of the process
    due = pacer.wait()
    assert due >= 20
    assert pacer.late_steps - late_before >= 19
    assert len(pacer.lateness_ns) == waits + 1
    assert set(pacer.percentiles_us()) == {'p50', 'p99', 'p999', 'max'}

