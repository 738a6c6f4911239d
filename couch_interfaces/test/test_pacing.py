"""The real-time loops' pacing (couch_interfaces.pacing): steps on a fixed grid, caught up
when late, with or without the active wait before each deadline; arbitrary deadlines; an
idle wait that does work meanwhile or abandons the wait. On a simulated clock, and once on
the real one."""

from __future__ import annotations

import time

import pytest

from couch_interfaces.pacing import Pacer

MS = 1_000_000


class SimClock:
    """A monotonic clock that moves 1 µs per reading (the cost of a read in an active
    wait) and by exactly the time slept."""

    def __init__(self) -> None:
        self.t_ns = 10 * MS
        self.slept_s: list[float] = []

    def __call__(self) -> int:
        self.t_ns += 1_000
        return self.t_ns

    def sleep(self, seconds: float) -> bool:
        self.slept_s.append(seconds)
        self.t_ns += int(round(seconds * 1e9))
        return True


def test_steps_land_on_the_grid_and_are_never_early() -> None:
    clock = SimClock()
    pacer = Pacer(MS, clock_ns=clock, idle=clock.sleep)
    for n in range(1, 51):
        assert pacer.wait() == 1
        assert pacer.steps == n
        assert clock.t_ns >= pacer.start_ns + n * MS
    assert pacer.late_steps == 0
    assert len(pacer.lateness_ns) == 50
    assert max(pacer.lateness_ns) < 10_000  # a few clock reads after each deadline


def test_a_held_up_loop_catches_up_and_counts_the_late_steps() -> None:
    clock = SimClock()
    pacer = Pacer(MS, clock_ns=clock, idle=clock.sleep)
    pacer.wait()
    clock.t_ns += 20 * MS  # the process was paused for 20 periods
    due = pacer.wait()
    assert due == 20
    assert pacer.steps == 21 and pacer.late_steps == 19
    assert max(pacer.lateness_ns) >= 19 * MS
    assert pacer.wait() == 1  # back on the grid


def test_the_active_wait_covers_the_last_part_before_the_deadline() -> None:
    clock = SimClock()
    pacer = Pacer(MS, busy_wait_ns=300_000, clock_ns=clock, idle=clock.sleep)
    pacer.wait()
    assert clock.slept_s, 'slept until the active wait'
    assert all(s <= (MS - 300_000) * 1e-9 + 1e-12 for s in clock.slept_s)
    assert pacer.lateness_ns[-1] <= 1_000  # spun to the deadline, read by read


def test_an_arbitrary_deadline_and_an_idle_wait_that_works_meanwhile() -> None:
    clock = SimClock()
    done: list[float] = []

    def read_the_line(seconds: float) -> bool:
        chunk = min(seconds, 0.0002)  # a select() that returns when input arrives
        done.append(chunk)
        clock.t_ns += int(chunk * 1e9)
        return True

    pacer = Pacer(MS, clock_ns=clock, idle=read_the_line)
    deadline = clock.t_ns + 5 * MS
    lateness = pacer.wait_until(deadline)
    assert lateness is not None and 0 <= lateness < 10_000
    assert len(done) >= 25  # the idle wait ran over and over until the deadline
    assert clock.t_ns >= deadline


def test_an_idle_wait_that_answers_false_abandons_the_wait() -> None:
    clock = SimClock()
    pacer = Pacer(MS, clock_ns=clock, idle=lambda _s: False)  # a stop
    assert pacer.wait() == 0
    assert pacer.steps == 0 and not pacer.lateness_ns
    assert pacer.wait_until(clock.t_ns + MS) is None


def test_restart_starts_the_grid_from_now() -> None:
    clock = SimClock()
    pacer = Pacer(MS, clock_ns=clock, idle=clock.sleep)
    pacer.wait()
    clock.t_ns += 50 * MS
    pacer.restart()
    assert pacer.steps == 0
    assert pacer.wait() == 1


@pytest.mark.parametrize(('period_ns', 'busy_wait_ns'), [(0, 0), (-1, 0), (MS, -1)])
def test_a_period_or_active_wait_that_cannot_pace_is_refused(period_ns: int, busy_wait_ns: int) -> None:
    with pytest.raises(ValueError, match='pacing needs'):
        Pacer(period_ns, busy_wait_ns=busy_wait_ns)


def test_percentiles_empty_and_filled() -> None:
    clock = SimClock()
    pacer = Pacer(MS, clock_ns=clock, idle=clock.sleep)
    assert pacer.percentiles_us() == {'p50': 0.0, 'p99': 0.0, 'p999': 0.0, 'max': 0.0}
    for _ in range(10):
        pacer.wait()
    stats = pacer.percentiles_us()
    assert set(stats) == {'p50', 'p99', 'p999', 'max'}
    assert 0.0 < stats['p50'] <= stats['p99'] <= stats['max'] < 10.0


def test_on_the_real_clock_no_step_starts_before_its_deadline() -> None:
    pacer = Pacer(MS, busy_wait_ns=200_000)
    while pacer.steps < 30:
        pacer.wait()
        assert time.monotonic_ns() >= pacer.start_ns + pacer.steps * pacer.period_ns
