"""EstopLatch: an e-stop latches; a reset inside the hold is refused with the reason."""

from __future__ import annotations

import math

import pytest

from couch_interfaces.errors import ContractError, NonFiniteError
from couch_interfaces.estop import DEFAULT_HOLD_S, EstopLatch


def test_nothing_latched_a_reset_is_accepted() -> None:
    latch = EstopLatch()
    assert not latch.latched and latch.estop_s is None and latch.hold_s == DEFAULT_HOLD_S == 1.0
    assert latch.reset(0.0) == (True, 'no e-stop latched')


def test_a_reset_inside_the_hold_is_refused_with_the_reason_and_the_latch_stays() -> None:
    latch = EstopLatch(1.0)
    latch.estop(10.0)
    assert latch.latched and latch.estop_s == 10.0
    assert latch.reset(10.3) == (
        False, 'e-stop 0.3 s ago: a reset needs the e-stop released for at least 1 s')
    assert latch.latched
    ok, why = latch.reset(11.0)  # exactly the hold: released
    assert ok and why == 'e-stop released 1.0 s ago: reset'
    assert not latch.latched
    assert latch.reset(11.1) == (True, 'no e-stop latched')


def test_the_refusal_never_reads_as_if_the_hold_had_passed() -> None:
    latch = EstopLatch(1.0)
    latch.estop(0.0)
    ok, why = latch.reset(0.96)
    assert not ok and why.startswith('e-stop 0.9 s ago')


def test_a_later_estop_restarts_the_hold_an_earlier_time_does_not() -> None:
    latch = EstopLatch(1.0)
    latch.estop(0.0)
    latch.estop(0.8)
    assert not latch.reset(1.5)[0]  # 0.7 s after the second
    latch.estop(0.2)  # a time from before the last one (another clock's report, late)
    assert latch.estop_s == 0.8
    assert latch.reset(1.8)[0]


def test_a_reset_before_the_estop_time_is_refused() -> None:
    latch = EstopLatch(0.5)
    latch.estop(5.0)
    assert not latch.reset(4.0)[0]  # a clock that went backwards never releases it
    assert latch.latched


def test_a_zero_hold_accepts_a_reset_at_once() -> None:
    latch = EstopLatch(0.0)
    latch.estop(2.0)
    assert latch.reset(2.0)[0] and not latch.latched


def test_an_estop_after_a_reset_latches_again() -> None:
    latch = EstopLatch(1.0)
    latch.estop(0.0)
    assert latch.reset(1.0)[0]
    latch.estop(3.0)
    assert latch.latched and not latch.reset(3.5)[0]


@pytest.mark.parametrize('hold_s', [-0.1, -1e-12])
def test_a_negative_hold_is_refused(hold_s: float) -> None:
    with pytest.raises(ContractError, match=rf'e-stop reset hold is {hold_s!r} s; it must be >= 0'):
        EstopLatch(hold_s)


@pytest.mark.parametrize('hold_s', [math.nan, math.inf])
def test_a_hold_that_is_not_finite_is_refused(hold_s: float) -> None:
    with pytest.raises(NonFiniteError, match='e-stop reset hold is .* a finite time is required'):
        EstopLatch(hold_s)


@pytest.mark.parametrize('when', [math.nan, math.inf, -math.inf])
def test_times_that_are_not_finite_are_refused(when: float) -> None:
    latch = EstopLatch()
    with pytest.raises(NonFiniteError, match='e-stop time'):
        latch.estop(when)
    assert not latch.latched
    latch.estop(0.0)
    with pytest.raises(NonFiniteError, match='reset time'):
        latch.reset(when)
    assert latch.latched  # a NaN time never releases the brakes
