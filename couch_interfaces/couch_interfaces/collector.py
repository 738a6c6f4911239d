"""The garbage collector's pauses, measured, for the reports of the suite's real-time loops.

CPython's cyclic collector runs in whichever thread allocates when a generation's count
crosses its threshold, and holds the interpreter lock throughout: a loop thread that wakes
meanwhile waits for the whole collection, whichever thread started it. A collection of the
oldest generation walks every tracked object of the process (rclpy, numpy, scipy and numba
bring some 10⁵), the younger ones only the objects allocated since. ``CollectorWatch``
times every collection through ``gc.callbacks``, so that a node can say on ``/diagnostics``
how long the collector held it up; the clock is an argument (``time.perf_counter_ns`` by
default), so the accounting is tested on a simulated one.

``freeze_startup_heap`` keeps the collector out of the loop: called once a node has started,
before its loop, it moves everything allocated so far (the imports, the node itself) to the
collector's permanent generation (``gc.freeze``), which no collection walks again. The
oldest generation's collections then walk only what the loop keeps alive. Measured on
``couch_replay`` playing 60 s of a 1 kHz bag (``bench/bench_loops.py``): without it one
collection of the oldest generation took 23 ms during the play and 25 messages went out
late; with it none ran during the play, and 6 went out late.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from typing import Any

#: The collector's generations.
GENERATIONS = (0, 1, 2)


class CollectorWatch:
    """Counts and times the collector's runs per generation while installed.

    Args:
        clock_ns: a monotonic clock, ns.
    """

    def __init__(self, clock_ns: Callable[[], int] = time.perf_counter_ns) -> None:
        self.clock_ns = clock_ns
        self.collections = [0, 0, 0]
        self.longest_ns = [0, 0, 0]
        self._started_ns: int | None = None

    def install(self) -> CollectorWatch:
        """Start watching (once); returns self."""
        if self._callback not in gc.callbacks:
            gc.callbacks.append(self._callback)
        return self

    def uninstall(self) -> None:
        """Stop watching."""
        if self._callback in gc.callbacks:
            gc.callbacks.remove(self._callback)

    def _callback(self, phase: str, info: dict[str, Any]) -> None:
        if phase == 'start':
            self._started_ns = self.clock_ns()
            return
        if self._started_ns is None:  # installed during a collection
            return
        generation = int(info['generation'])
        if generation in GENERATIONS:
            self.collections[generation] += 1
            self.longest_ns[generation] = max(self.longest_ns[generation],
                                              self.clock_ns() - self._started_ns)
        self._started_ns = None

    @property
    def longest_us(self) -> float:
        """The longest collection of any generation so far, µs."""
        return max(self.longest_ns) * 1e-3

    def describe(self) -> str:
        """One line, as /diagnostics reports it: ``gen0 120 (max 80 us), gen1 11 (…), gen2 0``."""
        return ', '.join(
            f'gen{g} {n}' + (f' (max {self.longest_ns[g] * 1e-3:.0f} us)' if n else '')
            for g, n in enumerate(self.collections))


def freeze_startup_heap() -> None:
    """Collect once, then move every object alive now to the permanent generation.

    The one full collection this costs (10-25 ms in a node) happens here, before the loop.
    """
    gc.collect()
    gc.freeze()
