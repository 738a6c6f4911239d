"""Tumour positions: stamp, plausibility and excursion checks (pure, no ROS)."""

from __future__ import annotations

import numpy as np
import pytest

from couch_controller.tumour_input import Refusal, TumourGate, TumourLimits


def mm(*xyz: float) -> np.ndarray:
    return np.array(xyz) * 1e-3


def test_a_regular_stream_is_accepted() -> None:
    gate = TumourGate()
    for k in range(50):
        t = 0.2 * k
        assert gate.check(t, mm(0, 5 * np.sin(t), 0), now_s=t + 0.05) is None
    assert gate.accepted == 50 and gate.counts.count == 0 and gate.consecutive == 0


@pytest.mark.parametrize(('t_s', 'position', 'kind', 'words'), [
    (60.0, mm(0, 1, 0), Refusal.FUTURE, 'in the future'),
    (8.0, mm(0, 1, 0), Refusal.STALE, 's old'),
    (10.0, mm(0, 50, 0), Refusal.DISPLACEMENT, '50.0 mm beyond the plausible 40 mm'),
    (10.0, mm(1000, 0, 0), Refusal.DISPLACEMENT, 'beyond the plausible'),
    (10.0, np.array([np.nan, 0, 0]), Refusal.MALFORMED, 'not finite'),
])
def test_a_bad_sample_is_refused_with_its_reason(t_s: float, position: np.ndarray,
                                                 kind: Refusal, words: str) -> None:
    gate = TumourGate()
    reason = gate.check(t_s, position, now_s=10.0)
    assert reason is not None and words in reason
    assert gate.counts.total == {kind: 1} and gate.consecutive == 1 and gate.accepted == 0


def test_a_future_sample_does_not_block_the_ones_after_it() -> None:
    """The finding: one sample stamped now + 60 s made every later one 'not after the last'."""
    gate = TumourGate()
    assert gate.check(70.0, mm(0, 1, 0), now_s=10.0) is not None
    assert gate.check(10.2, mm(0, 1, 0), now_s=10.2) is None


def test_repeated_and_out_of_order_samples_are_refused() -> None:
    gate = TumourGate()
    assert gate.check(1.0, mm(0, 1, 0), now_s=1.0) is None
    assert 'repeated' in (gate.check(1.0, mm(0, 1, 0), now_s=1.05) or '')
    assert 'older than the last' in (gate.check(0.9, mm(0, 1, 0), now_s=1.05) or '')
    assert gate.counts.total == {Refusal.NOT_AFTER_LAST: 2}


def test_a_jump_faster_than_a_tumour_moves_is_refused() -> None:
    gate = TumourGate()
    assert gate.check(1.0, mm(0, 0, 0), now_s=1.0) is None
    # 30 mm in 10 ms: 3 m/s.
    reason = gate.check(1.01, mm(0, 30, 0), now_s=1.01)
    assert reason is not None and gate.counts.total == {Refusal.SPEED: 1}
    # 30 mm in 0.2 s is 150 mm/s: plausible.
    assert gate.check(1.2, mm(0, 30, 0), now_s=1.2) is None


def test_a_fast_burst_of_small_steps_cannot_walk_the_tumour_away() -> None:
    """1 kHz samples, each 1.9 mm (within the noise allowance) beyond the last: the window
    of recent samples refuses the walk after a few steps."""
    gate = TumourGate()
    assert gate.check(1.0, mm(0, 0, 0), now_s=1.0) is None
    accepted = []
    for k in range(1, 200):
        t = 1.0 + 1e-3 * k
        if gate.check(t, mm(0, 1.9 * k, 0), now_s=t) is None:
            accepted.append(1.9 * k)
    assert max(accepted) < 4.0  # mm: the noise allowance plus 0.3 m/s for a few ms
    assert gate.too_many


def test_refusals_in_a_row_and_the_summary() -> None:
    gate = TumourGate(TumourLimits(max_consecutive_refusals=3))
    assert gate.check(1.0, mm(0, 1, 0), now_s=1.0) is None
    for k in range(3):
        assert not gate.too_many
        gate.check(1.1 + 0.1 * k, mm(0, 900, 0), now_s=1.1 + 0.1 * k)
    assert gate.too_many
    assert gate.counts.take_recent() == {Refusal.DISPLACEMENT: 3}
    assert gate.counts.take_recent() == {}  # a new second
    assert gate.counts.count == 3  # the totals stay
    assert gate.check(1.5, mm(0, 1, 0), now_s=1.5) is None and not gate.too_many


def test_the_reference_stays_within_the_excursion_limit() -> None:
    gate = TumourGate(TumourLimits(max_excursion_m=0.05))
    assert gate.check_offset(mm(0, -49, 0)) is None
    assert 'excursion limit 50 mm' in (gate.check_offset(mm(0, -51, 0)) or '')
    assert gate.check_offset(np.array([np.inf, 0, 0])) is not None
    assert gate.counts.total == {Refusal.EXCURSION: 2}


@pytest.mark.parametrize('bad', [{'max_age_s': -1.0}, {'max_speed_m_s': float('nan')},
                                 {'max_consecutive_refusals': 0}])
def test_limits_refuse_nonsense(bad: dict) -> None:
    with pytest.raises(ValueError, match=next(iter(bad))):
        TumourLimits(**bad)


