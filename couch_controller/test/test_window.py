"""SampleWindow: the sliding window of timed samples behind the predictors and estimators."""

from __future__ import annotations

import math

import numpy as np

from couch_controller.window import SampleWindow


def test_keeps_the_last_seconds_through_compactions_and_growth() -> None:
    w = SampleWindow(1.0, 2, capacity=4)
    times = np.arange(0.0, 10.0, 0.1)
    for i, t in enumerate(times):
        w.append(float(t), np.array([i, -i]))
        kept = times[(times <= t) & (t - times <= 1.0)]
        assert np.allclose(w.t, kept)
        assert np.allclose(w.values[:, 0], np.round(kept / 0.1))
        assert np.allclose(w.values[:, 1], -w.values[:, 0])
        assert w.newest_t == t and w.oldest_t == kept[0]


def test_a_long_gap_keeps_the_minimum_count_and_the_count_is_capped() -> None:
    w = SampleWindow(0.5, 1, min_count=2)
    for t in (0.0, 0.1, 10.0):
        w.append(t, np.array([t]))
    assert list(w.t) == [0.1, 10.0]  # the oldest beyond keep_s dropped, two kept
    capped = SampleWindow(math.inf, 1, max_count=3)
    for t in range(10):
        capped.append(float(t), np.array([t]))
    assert list(capped.t) == [7.0, 8.0, 9.0]
    capped.clear()
    assert len(capped) == 0
