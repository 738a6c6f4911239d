"""Fixed-rate loops on the monotonic clock: the one pacing helper of the suite's real-time
loops (the plant node's stepping thread, the mock device's loop, the replay thread).

A loop asks :class:`Pacer` to wait for its next deadline, on a fixed grid (``wait``: a
step of ``period_ns`` after the last, caught up when late) or at any time (``wait_until``:
the replay's next message). Each wait passes the time until ``busy_wait_ns`` before the
deadline in ``idle`` (``time.sleep`` unless the loop has something to do meanwhile, as the
mock device reads its line) and then waits actively. The active wait makes wake-ups
punctual on a core the process has to itself, at the cost of that share of the core; under
SCHED_FIFO the sleep itself ends on time, and the active wait would only take the core from
every other process, so real-time loops pass 0. Every wake-up's lateness is kept for
percentiles.

The clock and the idle wait are arguments (``time.monotonic_ns`` and ``time.sleep`` by
default), so the pacing is tested on a simulated clock.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable

import numpy as np

#: Idle wait: called with the seconds to pass; returns False to abandon the wait (a stop).
Idle = Callable[[float], bool | None]


def _sleep(seconds: float) -> bool:
    time.sleep(seconds)
    return True


class Pacer:
    """Deadlines on the monotonic clock, with catch-up and lateness statistics.

    Args:
        period_ns: the grid's step period (``wait``).
        busy_wait_ns: the active wait before each deadline, 0 to sleep only.
        window: how many recent wake-up latenesses to keep for percentiles.
        clock_ns: the monotonic clock, ns.
        idle: how to pass the time before the active wait (see ``Idle``).
    """

    def __init__(self, period_ns: int, *, busy_wait_ns: int = 0, window: int = 60_000,
                 clock_ns: Callable[[], int] = time.monotonic_ns, idle: Idle = _sleep) -> None:
        if period_ns <= 0 or busy_wait_ns < 0:
            msg = f'pacing needs period_ns > 0 and busy_wait_ns >= 0, got {period_ns}, {busy_wait_ns}'
            raise ValueError(msg)
        self.period_ns = period_ns
        self.busy_wait_ns = busy_wait_ns
        self.clock_ns = clock_ns
        self.idle = idle
        self.start_ns = clock_ns()
        self.steps = 0  # grid steps handed out by ``wait``
        self.late_steps = 0  # grid steps that started more than one period after their deadline
        self.lateness_ns: collections.deque[int] = collections.deque(maxlen=window)

    def restart(self) -> None:
        """Start the grid again from now (a new run of the loop)."""
        self.start_ns, self.steps = self.clock_ns(), 0

    def wait_until(self, deadline_ns: int, idle: Idle | None = None) -> int | None:
        """Block until ``deadline_ns``; return the wake-up's lateness, ns (kept for the
        percentiles), or None if ``idle`` (default: this pacer's) abandoned the wait."""
        idle = idle or self.idle
        while (remaining := deadline_ns - self.clock_ns()) > self.busy_wait_ns:
            if idle((remaining - self.busy_wait_ns) * 1e-9) is False:
                return None
        while (now := self.clock_ns()) < deadline_ns:
            pass
        self.lateness_ns.append(now - deadline_ns)
        return now - deadline_ns

    def wait(self, idle: Idle | None = None) -> int:
        """Block until the next grid step is due; return how many steps are due now (>= 1,
        more when late: the loop catches up), or 0 if ``idle`` abandoned the wait. The
        caller runs that many steps; they count as handed out."""
        if self.wait_until(self.start_ns + (self.steps + 1) * self.period_ns, idle) is None:
            return 0
        due = max(int((self.clock_ns() - self.start_ns) // self.period_ns - self.steps), 1)
        self.late_steps += due - 1
        self.steps += due
        return due

    def percentiles_us(self) -> dict[str, float]:
        """Wake-up lateness p50, p99, p99.9 and max over the window, µs."""
        if not self.lateness_ns:
            return {'p50': 0.0, 'p99': 0.0, 'p999': 0.0, 'max': 0.0}
        values = np.fromiter(self.lateness_ns, dtype=np.int64) * 1e-3
        p50, p99, p999 = np.percentile(values, [50, 99, 99.9])
        return {'p50': float(p50), 'p99': float(p99), 'p999': float(p999), 'max': float(values.max())}
