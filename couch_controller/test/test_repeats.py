"""Repeated rejections of one request are reported once a second, with their count."""

from __future__ import annotations

from couch_controller.repeats import REPEAT_S, RepeatedRejections


def test_one_request_refused_again_and_again_is_reported_once_a_second_with_a_count() -> None:
    r = RepeatedRejections()
    assert r.report(7, 'duplicate request', 0.0) == 0
    assert all(r.report(7, 'duplicate request', k * 0.005) is None for k in range(1, 150))
    assert r.report(7, 'duplicate request', REPEAT_S) == 149
    assert r.report(7, 'duplicate request', REPEAT_S + 0.1) is None


def test_a_reason_whose_numbers_change_is_one_reason() -> None:
    r = RepeatedRejections()
    assert r.report(7, 'header.stamp is 0.51 s old; at most 0.5 s', 0.0) == 0
    assert r.report(7, 'header.stamp is 0.52 s old; at most 0.5 s', 0.01) is None
    assert r.report(7, 'couch busy: moving', 0.02) == 0  # another reason: reported


def test_distinct_requests_are_each_reported() -> None:
    r = RepeatedRejections()
    assert [r.report(stamp, 'one correction per press', 0.0) for stamp in range(100)] == [0] * 100


def test_memory_is_bounded_and_a_forgotten_request_is_reported_again() -> None:
    r = RepeatedRejections(remembered=4)
    for stamp in range(10):
        r.report(stamp, 'x', 0.0)
    assert len(r._seen) == 4
    assert r.report(0, 'x', 0.1) == 0  # forgotten: reported again
    assert r.report(9, 'x', 0.1) is None  # remembered: held back
