"""couch_record's free-space estimate and its last line (pure: no ROS, no clock)."""

from __future__ import annotations

import math

import pytest

from couch_sim.bags.record_watch import (
    FreeSpaceTrend,
    failure_reason,
    final_line,
    minutes_left,
    space_warning,
)


def test_minutes_left_at_a_rate() -> None:
    assert minutes_left(6_000_000, 100_000.0) == pytest.approx(1.0)
    assert minutes_left(0, 100_000.0) == 0.0
    assert minutes_left(-5, 100_000.0) == 0.0  # a full disk is not a negative time
    assert minutes_left(1_000, 0.0) == math.inf
    assert minutes_left(1_000, -3.0) == math.inf  # space freed: no end in sight


def test_the_warning_gives_the_estimate_under_the_threshold_only() -> None:
    text = space_warning(1_200_000, 200_000.0, 5.0)
    assert text == ('disk nearly full: 1.2 MB free, 0.1 min left at 200.0 kB/s '
                    '(warns under 5 min)')
    assert space_warning(600_000_000, 200_000.0, 5.0) is None  # 50 min
    assert space_warning(1_200_000, 0.0, 5.0) is None
    assert space_warning(0, 200_000.0, 0.0) is None  # 0: off


def test_the_trend_takes_the_faster_of_own_writes_and_falling_free_space() -> None:
    trend = FreeSpaceTrend(window_s=10.0)
    assert trend.rate_bytes_per_s() is None and trend.warning(5.0) is None
    trend.add(0.0, 10_000_000, 0)
    assert trend.rate_bytes_per_s() is None
    trend.add(1.0, 9_800_000, 150_000)  # the disk fills faster than the recorder writes
    assert trend.rate_bytes_per_s() == pytest.approx(200_000.0)
    trend.add(2.0, 9_800_000, 450_000)  # a split not landed yet: the own rate counts
    assert trend.rate_bytes_per_s() == pytest.approx(225_000.0)
    assert trend.warning(5.0) is not None and '9.8 MB free' in trend.warning(5.0)
    assert trend.warning(0.5) is None  # 0.73 min left
    # Old samples leave the window: the rate follows the present.
    for k in range(3, 30):
        trend.add(float(k), 9_800_000, 450_000)
    assert trend.rate_bytes_per_s() == 0.0 and trend.warning(5.0) is None
    with pytest.raises(ValueError, match='time order'):
        trend.add(29.0, 1, 1)
    with pytest.raises(ValueError, match='window_s'):
        FreeSpaceTrend(0.0)


def test_the_last_line_reads_back_for_the_room() -> None:
    line = final_line('/mnt/.bag.recording-7/split_5/split_5.mcap: cannot close split 5: '
                      '[Errno 28] No space left on device (ENOSPC)', 22_444, 5_961, 16_483,
                      '/mnt/bag')
    assert line.startswith('couch_record: recording failed: /mnt/')
    assert line.endswith('; 22444 messages received, 5961 recorded in /mnt/bag, 16483 lost')
    assert failure_reason(['[couch_record] other', f'[couch_record] {line}']) == \
        line.removeprefix('couch_record: recording failed: ')
    assert failure_reason(['nothing of the kind']) is None
    long = final_line('x' * 5000, 1, 0, 1, 'b')
    assert len(long) < 400 and failure_reason([long]) is not None
