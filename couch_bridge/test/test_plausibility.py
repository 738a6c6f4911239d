"""MotionCheck: statuses judged by the joints' speed limits and the device's own stamps."""

from __future__ import annotations

import numpy as np
import pytest

from couch_bridge.plausibility import MAX_REASON_CHARS, MotionCheck, Verdict

#: The hexapod's legs: 20.09 mm/s each.
LIMITS = np.full(6, 0.02009)
LEGS = [f'base_leg_{k}' for k in range(1, 7)]
MS = 1000  # µs


def check(**settings: object) -> MotionCheck:
    return MotionCheck(LIMITS, LEGS, ['m'] * 6, **settings)  # type: ignore[arg-type]


def at_speed(t_us: int, fraction: float = 1.0) -> np.ndarray:
    """Where legs moving at ``fraction`` of their limit since device time 0 are at ``t_us``
    (leg 2 backwards)."""
    q = LIMITS * fraction * t_us * 1e-6
    q[1] = -q[1]
    return q


def test_the_first_status_seeds_the_check_wherever_the_couch_is() -> None:
    c = check()
    assert c.judge(123_456_789, np.full(6, 0.2)).verdict is Verdict.SEEDED
    assert (c.accepted, c.seeds) == (1, 1)
    # Judged by it from then on: 1 ms later, the same place.
    assert c.judge(123_457_789, np.full(6, 0.2)).verdict is Verdict.ACCEPTED


def test_a_couch_at_full_speed_is_accepted_at_every_status_rate() -> None:
    for period_us in (1 * MS, 10 * MS, 50 * MS):
        c = check()
        for k in range(200):
            judged = c.judge(k * period_us, at_speed(k * period_us))
            assert judged.accepted, (period_us, k, judged.reason)
        assert c.refused_implausible == c.refused_out_of_order == 0


def test_the_issue_31_step_is_refused_with_its_reason() -> None:
    """5.7 mm in 2.7 ms on legs limited to 20.09 mm/s: 105 times the limit."""
    c = check()
    here = np.zeros(6)
    c.judge(1_000_000, here)
    there = here.copy()
    there[3] += 0.0057
    judged = c.judge(1_002_700, there)
    assert judged.verdict is Verdict.IMPLAUSIBLE and not judged.accepted
    assert judged.reason == ('status at 1.002700 s implausible: base_leg_4 moved 0.005700 m in '
                             '2.700 ms of device time (2.111 m/s), beyond 1.5 × its limit of '
                             '0.02009 m/s (allowed 0.000083 m)')
    assert c.refused_implausible == 1 and c.last_reason == judged.reason
    # The refused status is not the reference: the couch where it was is still accepted.
    assert c.judge(1_012_700, here).verdict is Verdict.ACCEPTED
    assert c.consecutive_refusals == 0


def test_a_hold_up_with_stale_positions_then_the_catch_up_is_refused() -> None:
    """The old mock device: statuses at full speed every 10 ms; after a 0.3 s hold-up one
    with the present time and the positions of before it (slower than the limit: taken),
    then the true positions 10 ms later, 0.31 s of motion in 10 ms: refused."""
    c = check()
    for k in range(50):
        assert c.judge(k * 10 * MS, at_speed(k * 10 * MS)).accepted
    held_us = 49 * 10 * MS
    assert c.judge(held_us + 300 * MS, at_speed(held_us)).accepted
    judged = c.judge(held_us + 310 * MS, at_speed(held_us + 310 * MS))
    assert judged.verdict is Verdict.IMPLAUSIBLE, judged


@pytest.mark.parametrize(('fraction', 'accepted'), [(1.49, True), (1.51, False)])
def test_the_margin_is_1_5_times_the_limit(fraction: float, accepted: bool) -> None:
    # 0.2 s between the statuses: 6 mm at 1.5 times the limit, the 2 µm allowance 0.03 % of it.
    c = check()
    c.judge(0, at_speed(0))
    assert c.judge(200 * MS, at_speed(200 * MS, fraction)).accepted is accepted


def test_a_wider_margin_takes_a_faster_step() -> None:
    c = check(margin=3.0)
    c.judge(0, at_speed(0))
    assert c.judge(200 * MS, at_speed(200 * MS, 2.9)).accepted


def test_the_protocols_quantization_is_allowed_for() -> None:
    """A couch at rest whose positions round to the µm either way between two statuses 10 µs
    apart (1.5 × 20 mm/s × 10 µs is 0.3 µm)."""
    c = check()
    c.judge(0, np.full(6, 0.0100005))
    assert c.judge(10, np.full(6, 0.0100005 - 1e-6)).accepted
    assert c.judge(20, np.full(6, 0.0100005 + 1e-6)).accepted  # 2 µm from the last: allowed
    assert not c.judge(30, np.full(6, 0.0100005 - 2e-6)).accepted  # 3 µm: not


def test_a_long_gap_at_full_speed_is_consistent() -> None:
    """1 s without statuses while the legs move at their limit: 20 mm moved, 30 mm allowed."""
    c = check()
    c.judge(0, at_speed(0))
    assert c.judge(1_000_000, at_speed(1_000_000)).verdict is Verdict.ACCEPTED
    assert c.judge(2_900_000, at_speed(2_900_000)).verdict is Verdict.ACCEPTED  # 1.9 s


def test_a_gap_beyond_max_gap_s_is_a_clock_that_leapt() -> None:
    c = check()
    c.judge(0, np.zeros(6))
    judged = c.judge(3_600_000_000, np.full(6, 0.2))  # an hour on: any position "consistent"
    assert judged.verdict is Verdict.IMPLAUSIBLE
    assert 'beyond the 2 s that can be judged' in judged.reason


def test_statuses_at_or_before_the_last_accepted_are_out_of_order() -> None:
    c = check()
    c.judge(5_000_000, np.zeros(6))
    same = c.judge(5_000_000, np.zeros(6))
    older = c.judge(4_990_000, np.zeros(6))
    assert same.verdict is older.verdict is Verdict.OUT_OF_ORDER
    assert older.reason == ('status at 4.990000 s out of order: stamped 0.010000 s before the '
                            'last accepted one (5.000000 s)')
    assert (c.refused_out_of_order, c.refused_implausible, c.accepted) == (2, 0, 1)
    assert c.judge(5_010_000, np.zeros(6)).verdict is Verdict.ACCEPTED


def test_positions_that_are_not_the_couchs_are_refused() -> None:
    c = check()
    c.judge(0, np.zeros(6))
    assert c.judge(10 * MS, np.full(6, np.nan)).verdict is Verdict.IMPLAUSIBLE
    assert c.judge(20 * MS, np.zeros(5)).verdict is Verdict.IMPLAUSIBLE
    assert c.refused_implausible == 2


def test_a_run_of_refusals_is_a_fault_until_a_consistent_status() -> None:
    """Ten refusals in a row: a fault, begun once; it lasts while refusals go on and ends
    with the first status consistent with the last accepted one, which the growing
    allowance brings for a couch that stays put (here 10 mm away, taken 0.34 s later)."""
    c = check()
    c.judge(0, np.zeros(6))
    far = np.full(6, 0.01)
    began = [c.judge(k * MS, far).fault_began for k in range(1, 31)]
    assert began == [k == 9 for k in range(30)]
    assert c.faulted and c.faults == 1 and c.consecutive_refusals == 30
    assert 'base_leg_1 moved 0.010000 m in 30.000 ms' in c.last_reason
    t_us = 31 * MS
    while not c.judge(t_us, far).accepted:
        t_us += 10 * MS
        assert t_us < 1_000_000, 'never taken again'
    # 10 mm at 1.5 × 20.09 mm/s takes 0.332 s; the last refused status was 30 ms in.
    assert 330 * MS <= t_us <= 345 * MS, t_us
    assert not c.faulted and c.faults == 1 and c.consecutive_refusals == 0


def test_a_clock_that_leapt_ahead_needs_a_reseed() -> None:
    """One status stamped 1.5 s ahead, consistent (the couch at rest): every true status
    after it is out of order, a fault; a reseed (a reset, a new handshake) takes the next
    status as the couch."""
    c = check()
    c.judge(0, np.zeros(6))
    assert c.judge(1_500_000, np.zeros(6)).accepted  # a leap no check can tell from a gap
    for k in range(1, 20):
        assert c.judge(k * 10 * MS, np.zeros(6)).verdict is Verdict.OUT_OF_ORDER
    assert c.faulted
    c.reseed()
    assert not c.faulted
    assert c.judge(200 * MS, np.full(6, 0.05)).verdict is Verdict.SEEDED
    assert c.judge(210 * MS, np.full(6, 0.05)).verdict is Verdict.ACCEPTED
    assert (c.seeds, c.refused_out_of_order, c.faults) == (2, 19, 1)  # the counts stay


def test_reasons_are_short() -> None:
    c = MotionCheck(np.full(59, 0.01))  # the most joints a status carries
    c.judge(0, np.zeros(59))
    judged = c.judge(1, np.full(59, -1e300))
    assert judged.verdict is Verdict.IMPLAUSIBLE and len(judged.reason) <= MAX_REASON_CHARS
    judged = c.judge(2, np.full(59, np.nan))
    assert len(judged.reason) <= MAX_REASON_CHARS and judged.reason.endswith('…')
    assert 'joint 0 moved' in c.judge(3, np.full(59, 1.0)).reason  # unnamed joints, numbered


@pytest.mark.parametrize(('settings', 'said'), [
    ({'velocity_limits': [0.02, 0.0]}, 'velocity limits must be finite and > 0'),
    ({'velocity_limits': [0.02, float('inf')]}, 'velocity limits must be finite and > 0'),
    ({'velocity_limits': []}, 'velocity limits must be finite and > 0'),
    ({'margin': 1.0}, 'margin must be a finite number > 1'),
    ({'position_allowance': -1e-6}, 'position allowance must be finite and >= 0'),
    ({'fault_after': 0}, 'fault_after must be >= 1'),
    ({'max_gap_s': float('nan')}, 'max_gap_s must be finite and > 0'),
])
def test_settings_out_of_range_are_refused(settings: dict[str, object], said: str) -> None:
    args: dict[str, object] = {'velocity_limits': LIMITS, **settings}
    with pytest.raises(ValueError, match=said):
        MotionCheck(**args)  # type: ignore[arg-type]
