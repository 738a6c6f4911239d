"""The device's clock in the host's: stamp each status when the couch measured it.

A STATUS carries the device's time of the measurement (µs since the device started). The
host receives it some time later: the line, the device's and the host's scheduling, all of
which grow when the host is busy. Stamped at arrival, a couch state read 50 ms late looks
like a couch 50 ms behind its plan (at 20 mm/s, a millimetre of false following error).

The offset between the two clocks is estimated as the smallest ``arrival − device time``
seen over the last ``window_s`` (the frame that was delayed least; a minimum filter as in
network clock synchronization): every stamp is then ``device time + that offset``, which is
never later than its arrival and follows a slow drift of either clock. A device clock that
jumps (the device restarted, another device, a reconnect) or an offset that moves by more
than ``max_step_s`` restarts the estimate. No clock is read here: the caller gives the
arrival time.
"""

from __future__ import annotations

from collections import deque

#: How long an estimate of the smallest delay is kept, s.
DEFAULT_WINDOW_S = 10.0
#: An offset this far from the estimate means another clock: start again, s.
DEFAULT_MAX_STEP_S = 1.0


class DeviceClock:
    """Maps device times (µs) to host stamps (ns)."""

    def __init__(self, window_s: float = DEFAULT_WINDOW_S,
                 max_step_s: float = DEFAULT_MAX_STEP_S) -> None:
        self.window_ns = int(window_s * 1e9)
        self.max_step_ns = int(max_step_s * 1e9)
        # (arrival ns, offset ns), offsets increasing: the front is the window's minimum.
        self._offsets: deque[tuple[int, int]] = deque()
        self._last_device_ns: int | None = None
        self.restarts = 0

    def reset(self) -> None:
        """Forget the estimate (a new link: the device may be another one)."""
        self._offsets.clear()
        self._last_device_ns = None

    def stamp_ns(self, device_time_us: int, arrival_ns: int) -> int:
        """The host time at which the device measured a status it stamped ``device_time_us``,
        which arrived at ``arrival_ns``; never after ``arrival_ns``."""
        device_ns = device_time_us * 1000
        offset = arrival_ns - device_ns
        if self._last_device_ns is not None and (
                device_ns < self._last_device_ns
                or abs(offset - self._offsets[0][1]) > self.max_step_ns):
            self.reset()
            self.restarts += 1
        self._last_device_ns = device_ns
        while self._offsets and self._offsets[-1][1] >= offset:
            self._offsets.pop()  # never the minimum again while this one is in the window
        self._offsets.append((arrival_ns, offset))
        while self._offsets[0][0] < arrival_ns - self.window_ns:
            self._offsets.popleft()
        return device_ns + self._offsets[0][1]
