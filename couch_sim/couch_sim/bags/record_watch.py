"""What ``couch_record`` watches and says about itself: free space ahead, and its end.

- :func:`minutes_left` and :class:`FreeSpaceTrend`: how long the free space of the bag's
  file system lasts at the present write rate, sampled once a second by the recorder, and
  :func:`space_warning`, the warning it gives when that falls under ``warn_minutes_left``.
  The rate is the larger of the recorder's own (the bytes it writes) and the fall of the
  free space (which also counts what others write to the same disk, and the storage's own
  overhead), over the last ``window_s``: a disk that fills is seen whoever fills it.
- :data:`EXIT_WRITE_FAILED`, :func:`final_line` and :func:`failure_reason`: the recorder's
  exit status and last line after a failed write, and how a supervisor (``couch_room``)
  reads the reason back from its output.

Pure code (no rclpy, no clock: every time is an argument).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable

#: couch_record's exit status when it stopped at a failed write (2 is a refused start).
EXIT_WRITE_FAILED = 3
#: The start of couch_record's last line when it stopped at a failed write.
FAILED_PREFIX = 'couch_record: recording failed: '
#: The most characters of a reason quoted in a line.
REASON_CHARS = 300


def minutes_left(free_bytes: float, rate_bytes_per_s: float) -> float:
    """Minutes until ``free_bytes`` are used up at ``rate_bytes_per_s``; infinite when
    nothing is written (a rate of 0 or less)."""
    if rate_bytes_per_s <= 0.0:
        return math.inf
    return max(free_bytes, 0.0) / rate_bytes_per_s / 60.0


def _size(n_bytes: float) -> str:
    for unit, scale in (('GB', 1e9), ('MB', 1e6), ('kB', 1e3)):
        if abs(n_bytes) >= scale:
            return f'{n_bytes / scale:.1f} {unit}'
    return f'{n_bytes:.0f} B'


def space_warning(free_bytes: float, rate_bytes_per_s: float,
                  warn_minutes_left: float) -> str | None:
    """The warning when the free space lasts less than ``warn_minutes_left`` at the rate,
    with the estimate; None otherwise (and always for ``warn_minutes_left`` 0: off)."""
    left_min = minutes_left(free_bytes, rate_bytes_per_s)
    if not left_min < warn_minutes_left:
        return None
    return (f'disk nearly full: {_size(free_bytes)} free, {left_min:.1f} min left at '
            f'{_size(rate_bytes_per_s)}/s (warns under {warn_minutes_left:g} min)')


class FreeSpaceTrend:
    """The write rate onto a file system, from samples of its free space and of the bytes
    written: the larger of the two rates over the last ``window_s`` (see the module text).

    Args:
        window_s: how far back the rate looks, s; more than a split, so that the steps of
            the free space (a split lands at once) average out.
    """

    def __init__(self, window_s: float = 10.0) -> None:
        if not window_s > 0.0:
            raise ValueError(f'window_s must be > 0 s, got {window_s}')
        self.window_s = window_s
        self._samples: deque[tuple[float, float, float]] = deque()

    def add(self, t_s: float, free_bytes: float, written_bytes: float) -> None:
        """One sample at ``t_s`` (any monotonic time, s; later than the one before)."""
        if self._samples and t_s <= self._samples[-1][0]:
            raise ValueError(f'samples must come in time order: {t_s} s after '
                             f'{self._samples[-1][0]} s')
        self._samples.append((t_s, free_bytes, written_bytes))
        while len(self._samples) > 2 and t_s - self._samples[1][0] >= self.window_s:
            self._samples.popleft()

    @property
    def free_bytes(self) -> float | None:
        """The newest free space, or None before the first sample."""
        return self._samples[-1][1] if self._samples else None

    def rate_bytes_per_s(self) -> float | None:
        """The write rate, B/s; None until two samples."""
        if len(self._samples) < 2:
            return None
        (t0, free0, written0), (t1, free1, written1) = self._samples[0], self._samples[-1]
        dt_s = t1 - t0
        return max((written1 - written0) / dt_s, (free0 - free1) / dt_s, 0.0)

    def warning(self, warn_minutes_left: float) -> str | None:
        """:func:`space_warning` for the newest sample and the rate; None until two samples."""
        rate = self.rate_bytes_per_s()
        free = self.free_bytes
        if rate is None or free is None:
            return None
        return space_warning(free, rate, warn_minutes_left)


def _clip(text: str, chars: int = REASON_CHARS) -> str:
    line = ' '.join(text.split())
    return line if len(line) <= chars else line[:chars - 3] + '...'


def final_line(reason: str, received: int, recorded: int, lost: int, bag: str) -> str:
    """couch_record's last line after a failed write: why, and the counts, in which
    ``received == recorded + lost``."""
    return (f'{FAILED_PREFIX}{_clip(reason)}; {received} messages received, {recorded} '
            f'recorded in {_clip(bag)}, {lost} lost')


def failure_reason(lines: Iterable[str]) -> str | None:
    """What couch_record's output says it stopped for (the text of its last
    :func:`final_line`: the reason and the counts, at most three times ``REASON_CHARS``
    characters), or None if it said nothing."""
    found = None
    for line in lines:
        at = line.find(FAILED_PREFIX)
        if at >= 0:
            found = line[at + len(FAILED_PREFIX):]
    return None if found is None else _clip(found, 3 * REASON_CHARS)
