"""The collector watch: counts and longest pauses per generation, on a simulated clock."""

from __future__ import annotations

import gc

from couch_interfaces.collector import CollectorWatch


class Clock:
    def __init__(self) -> None:
        self.now_ns = 0

    def __call__(self) -> int:
        return self.now_ns


def test_each_collection_is_counted_and_timed_by_its_generation() -> None:
    clock = Clock()
    watch = CollectorWatch(clock_ns=clock)
    for generation, pause_ns in ((0, 50_000), (2, 7_000_000), (0, 80_000), (1, 10_000)):
        watch._callback('start', {'generation': generation})
        clock.now_ns += pause_ns
        watch._callback('stop', {'generation': generation})
    assert watch.collections == [2, 1, 1]
    assert watch.longest_ns == [80_000, 10_000, 7_000_000]
    assert watch.longest_us == 7000.0
    assert watch.describe() == 'gen0 2 (max 80 us), gen1 1 (max 10 us), gen2 1 (max 7000 us)'


def test_a_stop_without_its_start_is_not_counted() -> None:
    """Installed while a collection ran: its end alone says nothing of its length."""
    watch = CollectorWatch(clock_ns=Clock())
    watch._callback('stop', {'generation': 2})
    assert watch.collections == [0, 0, 0] and watch.describe() == 'gen0 0, gen1 0, gen2 0'


def test_installed_it_sees_the_real_collector_and_uninstalled_it_does_not() -> None:
    watch = CollectorWatch().install()
    try:
        assert watch.install() is watch and gc.callbacks.count(watch._callback) == 1
        gc.collect()
        assert watch.collections[2] >= 1 and watch.longest_ns[2] > 0
    finally:
        watch.uninstall()
    seen = watch.collections[2]
    gc.collect()
    assert watch.collections[2] == seen and watch._callback not in gc.callbacks
