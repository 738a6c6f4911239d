"""A sliding window of timed samples in one contiguous buffer.

The predictors, the lag estimator and the response identification keep the last seconds
or minutes of (time, values) and read them as arrays many times a second. Kept in deques,
every read rebuilt the arrays (20 minutes of 5 Hz samples: about a millisecond each time);
here the window is a slice of preallocated arrays, so a read is a view and an append is
amortized O(1): rows are added at the end and dropped from the front, and the live rows
are moved back to the start (or the buffer doubled) only when the end is reached.

numpy has no ring buffer of its own, and ``collections.deque`` gives no array view, hence
this small class. Pure numpy, no ROS; times are arguments.
"""

from __future__ import annotations

import numpy as np


class SampleWindow:
    """Samples (t, values of ``width``) kept for ``keep_s`` seconds behind the newest one
    (and at most ``max_count`` of them); at least ``min_count`` are always kept.

    Times must increase; the caller checks that (each has its own error for it).
    """

    def __init__(self, keep_s: float, width: int, *, min_count: int = 0,
                 max_count: int | None = None, capacity: int = 64):
        self.keep_s = float(keep_s)
        self.width = int(width)
        self.min_count = int(min_count)
        self.max_count = max_count
        self._t = np.empty(capacity)
        self._v = np.empty((capacity, self.width))
        self._head = self._tail = 0

    def __len__(self) -> int:
        return self._tail - self._head

    @property
    def t(self) -> np.ndarray:
        """Times (n,), oldest first: a view, valid until the next append."""
        return self._t[self._head:self._tail]

    @property
    def values(self) -> np.ndarray:
        """Values (n, width), oldest first: a view, valid until the next append."""
        return self._v[self._head:self._tail]

    @property
    def newest_t(self) -> float:
        return float(self._t[self._tail - 1])

    @property
    def oldest_t(self) -> float:
        return float(self._t[self._head])

    def clear(self) -> None:
        self._head = self._tail = 0

    def append(self, t_s: float, *parts: np.ndarray) -> None:
        """Add a sample at ``t_s``: its values, or consecutive parts of them (no
        concatenation needed)."""
        if self._tail == self._t.size:
            self._make_room()
        self._t[self._tail] = t_s
        if len(parts) == 1:
            self._v[self._tail] = parts[0]
        else:
            row, start = self._v[self._tail], 0
            for part in parts:
                stop = start + np.size(part)
                row[start:stop] = np.ravel(part)
                start = stop
        self._tail += 1
        t, head, keep = self._t, self._head, self.min_count
        while self._tail - head > keep and t_s - t[head] > self.keep_s:
            head += 1
        if self.max_count is not None:
            head = max(head, self._tail - self.max_count)
        self._head = head

    def _make_room(self) -> None:
        n = len(self)
        if 2 * n > self._t.size:  # more than half full of live rows: double it
            grown_t = np.empty(2 * self._t.size)
            grown_v = np.empty((2 * self._t.size, self.width))
            grown_t[:n], grown_v[:n] = self.t, self.values
            self._t, self._v = grown_t, grown_v
        else:
            self._t[:n] = self.t.copy()
            self._v[:n] = self.values.copy()
        self._head, self._tail = 0, n
