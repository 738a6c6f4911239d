"""Joint moves, keep-out zones, the motion state machine and correction planning."""

from __future__ import annotations

import math

import numpy as np
import pytest

from couch_controller.correction import (
    MOVE_RESPONSE_TIME_CONSTANT_S,
    CorrectionPlanner,
    CorrectionRejected,
)
from couch_controller.errors import SettingsError
from couch_controller.motion import (
    JointMove,
    KeepOutZone,
    MotionRefused,
    MotionState,
    Supervisor,
    SupervisorSettings,
    ZoneGuard,
)
from couch_kinematics.models import load_model
from couch_kinematics.poses import pose_from_correction

V, A = np.full(6, 0.02009), np.full(6, 0.07293)


def test_move_is_time_optimal_and_within_limits() -> None:
    goal = np.array([0.03, -0.01, 0.0, 0.0, 0.002, 0.015])
    move = JointMove(np.zeros(6), goal, V, A)
    # The longest joint (30 mm) cruises: T = d/v + v/a.
    assert move.duration_s == pytest.approx(0.03 / 0.02009 + 0.02009 / 0.07293)
    t = np.linspace(0.0, move.duration_s, 4001)
    q = np.array([move.position(x) for x in t])
    v = np.diff(q, axis=0) / np.diff(t)[:, None]
    a = np.diff(v, axis=0) / np.diff(t)[1:, None]
    assert np.all(np.abs(v) <= V * (1 + 1e-3))
    assert np.all(np.abs(a) <= A * (1 + 1e-2))
    assert move.position(-1.0) == pytest.approx(np.zeros(6))
    assert move.position(move.duration_s + 1.0) == pytest.approx(goal)
    # Every joint on one profile: the path is a straight line in joint space.
    mid = move.position(0.37)
    assert mid[0] * goal[5] - mid[5] * goal[0] == pytest.approx(0.0, abs=1e-12)


def test_following_error_lets_the_couch_run_late_but_not_off_the_path() -> None:
    move = JointMove(np.zeros(6), np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0]), V * 5, A * 5)
    limit = np.full(6, 0.01)
    t = 1.0  # cruising at 0.1 m/s
    late = move.position(t - 0.2)  # the couch got its goal 0.2 s late
    on_time = move.following_error(t, late)
    assert on_time[0] == pytest.approx(0.2 * V[0] * 5)  # 20 mm behind the plan at t: over 10 mm
    within = move.following_error(t, late, lag_s=0.3, limit=limit)
    assert np.max(np.abs(within)) <= 0.1 * 0.3 / (2 * 12) + 1e-12  # the τ grid's spacing
    # Later than the allowance, stuck at the start, off the path or ahead: still errors.
    later = move.following_error(t, move.position(t - 0.5), lag_s=0.3, limit=limit)
    assert later[0] > 0.01
    stuck = move.following_error(t, np.zeros(6), lag_s=0.3, limit=limit)
    assert stuck[0] > 0.01
    off = late + np.array([0.0, 0.011, 0.0, 0.0, 0.0, 0.0])
    assert abs(move.following_error(t, off, lag_s=0.3, limit=limit)[1]) > 0.01
    ahead = move.following_error(t, move.position(t + 0.2), lag_s=0.3, limit=limit)
    assert ahead[0] < -0.01


def test_short_move_is_triangular_and_scaled_move_slower() -> None:
    move = JointMove(np.zeros(6), np.full(6, 0.002), V, A)
    assert move.duration_s == pytest.approx(2 * math.sqrt(0.002 / 0.07293))
    slow = JointMove(np.zeros(6), np.full(6, 0.03), V, A, speed_scale=0.25)
    assert slow.duration_s > 3.0 * JointMove(np.zeros(6), np.full(6, 0.03), V, A).duration_s
    assert JointMove(np.zeros(6), np.zeros(6), V, A).duration_s == 0.0
    with pytest.raises(ValueError, match='non-finite'):
        JointMove(np.zeros(6), np.full(6, np.nan), V, A)


def test_keep_out_zone_distance_and_refusal_of_bad_boxes() -> None:
    zone = KeepOutZone('gantry', np.array([-0.5, 0.8, -0.2]), np.array([0.5, 1.2, 0.6]), 0.05)
    d = zone.distance_m(np.array([[0.0, 1.0, 0.0], [0.0, 0.7, 0.0], [0.6, 0.7, 0.0]]))
    assert d == pytest.approx([0.0, 0.1, math.hypot(0.1, 0.1)])
    with pytest.raises(ValueError, match='low < high'):
        KeepOutZone('bad', np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match='keep-out zone'):
        KeepOutZone.from_dict({'name': 'x', 'low_m': [0, 0]})


def planner(zones=(), max_translation_m: float = 0.1) -> CorrectionPlanner:
    return CorrectionPlanner(load_model('hexapod'), V, A, ZoneGuard(zones), max_translation_m)


def test_planner_accepts_a_correction_and_predicts_its_time() -> None:
    corr = pose_from_correction([0.003, -0.002, 0.004], np.radians([1.0, 0.5, -0.8]))
    plan = planner().plan(corr, np.eye(4), np.zeros(6), 10.0)
    assert plan.predicted_s == pytest.approx(plan.move.duration_s) and plan.predicted_s > 0.5
    assert plan.move.t0_s == 10.0
    assert load_model('hexapod').forward(plan.move.goal) == pytest.approx(corr, abs=1e-9)


@pytest.mark.parametrize(('translation', 'angles_deg', 'match'), [
    ([0.12, 0.0, 0.0], [0, 0, 0], 'exceeds the configured maximum'),
    ([0.0, 0.0, 0.0], [0, 12, 0], 'rotation .* exceeds'),
    ([0.0, 0.0, 0.2], [0, 0, 0], 'out of reach for the hexapod couch'),
])
def test_planner_rejects_out_of_range(translation, angles_deg, match) -> None:
    corr = pose_from_correction(translation, np.radians(angles_deg))
    limit = 0.5 if 'reach' in match else 0.1
    with pytest.raises(CorrectionRejected, match=match):
        planner(max_translation_m=limit).plan(corr, np.eye(4), np.zeros(6), 0.0)


def test_planner_rejects_non_rigid() -> None:
    corr = np.eye(4)
    corr[0, 0] = 1.01
    with pytest.raises(CorrectionRejected, match='malformed'):
        planner().plan(corr, np.eye(4), np.zeros(6), 0.0)


def test_path_into_a_keep_out_zone_is_refused_and_a_buffer_slows_the_move() -> None:
    # A box 30 mm beyond the table top's gantry end (y = 0.6 m): 40 mm toward it enters.
    zone = KeepOutZone('nozzle', np.array([-0.1, 0.63, -0.3]), np.array([0.1, 0.8, 0.0]), 0.02)
    toward = pose_from_correction([0.0, 0.04, 0.0], [0, 0, 0])
    with pytest.raises(CorrectionRejected, match="keep-out zone 'nozzle'"):
        planner([zone]).plan(toward, np.eye(4), np.zeros(6), 0.0)
    near = pose_from_correction([0.0, 0.015, 0.0], [0, 0, 0])
    plan = planner([zone]).plan(near, np.eye(4), np.zeros(6), 0.0)
    assert plan.in_buffer
    free = planner().plan(near, np.eye(4), np.zeros(6), 0.0)
    assert plan.predicted_s > free.predicted_s
    away = pose_from_correction([0.0, -0.02, 0.0], [0, 0, 0])
    assert not planner([zone]).plan(away, np.eye(4), np.zeros(6), 0.0).in_buffer


def sup() -> Supervisor:
    return Supervisor(SupervisorSettings(enable_timeout_s=0.5, state_timeout_s=0.25))


def test_motion_needs_a_held_enable() -> None:
    s = sup()
    with pytest.raises(MotionRefused, match='disabled'):
        s.begin(0.0, MotionState.MOVING)
    assert s.enable(0.0, True)[0] and s.state is MotionState.IDLE
    assert list(s.drive_actions) == ['reset']
    s.begin(0.1, MotionState.MOVING)
    s.tick(0.4, 0.01)
    assert s.state is MotionState.MOVING
    s.tick(0.6, 0.01)  # not refreshed within 0.5 s
    assert s.state is MotionState.DISABLED and 'not refreshed' in s.reason
    assert list(s.drive_actions)[-1] == 'stop'


def test_stop_needs_release_and_press_again() -> None:
    s = sup()
    s.enable(0.0, True)
    s.begin(0.0, MotionState.TRACKING)
    s.stop(0.1)
    assert s.state is MotionState.STOPPED and s.drive_actions[-1] == 'stop'
    assert not s.enable(0.2, True)[0]  # still held: refused
    s.enable(0.3, False)
    assert s.enable(0.4, True)[0] and s.state is MotionState.IDLE


def test_estop_latches_until_reset() -> None:
    """The enable, not refreshed after the e-stop, lapses: a lapse is no release (issue
    32), so the new press after the reset comes after a false."""
    s = sup()
    s.enable(0.0, True)
    s.estop(0.1)
    assert s.state is MotionState.ESTOP and s.drive_actions[-1] == 'estop'
    assert not s.enable(0.2, True)[0]
    ok, message = s.reset(0.35)  # 0.25 s after the e-stop: within the hold (1 s)
    assert not ok and 'e-stop 0.2 s ago' in message and s.state is MotionState.ESTOP
    assert s.drive_actions[-1] == 'estop'
    s.tick(0.8, 0.01)  # not refreshed since 0.2 s: the enable lapsed
    assert s.reset(1.1)[0] and s.state is MotionState.DISABLED
    assert s.drive_actions[-1] == 'reset'
    assert not s.enable(1.15, True)[0]  # the lapse stands
    s.enable(1.15, False)
    assert s.enable(1.2, True)[0] and s.state is MotionState.IDLE  # a new press


def test_watchdogs_fault() -> None:
    s = sup()
    s.enable(0.0, True)
    s.begin(0.0, MotionState.MOVING)
    s.tick(0.1, 0.5)
    assert s.state is MotionState.FAULT and 'couch state not arriving' in s.reason
    assert not s.reset(0.2, state_ok=False)[0]
    assert s.reset(0.3, state_ok=True)[0]
    s.enable(0.3, False)  # released and pressed again: the hold was on at the fault
    s.enable(0.3, True)
    s.begin(0.3, MotionState.MOVING)
    s.tick(0.4, 0.01, np.array([0.0, 0.02, 0, 0, 0, 0]))
    assert s.state is MotionState.FAULT and 'following error of joint 2' in s.reason
    reasons = [t.reason for t in s.transitions]
    assert reasons[0] == 'enabled' and any('following error' in r for r in reasons)


def test_no_enable_without_couch_state() -> None:
    s = sup()
    ok, message = s.enable(0.0, True, state_ok=False)
    assert not ok and 'no couch state' in message and s.state is MotionState.DISABLED
    # Nothing was stopped: the hold pressed before the couch state came enables once it has.
    assert s.enable(0.2, True)[0] and s.state is MotionState.IDLE


def test_one_correction_per_press_of_the_enable() -> None:
    s = sup()
    s.enable(0.0, True)
    s.begin(0.0, MotionState.MOVING)
    s.end(1.0, MotionState.MOVING, 'correction settled')
    s.enable(1.1, True)  # still held: a refresh, not a press
    with pytest.raises(MotionRefused, match='one correction per press'):
        s.begin(1.2, MotionState.MOVING)
    s.begin(1.2, MotionState.TRACKING)  # tracking is not a correction
    s.end(1.3, MotionState.TRACKING, 'tracking input stale')
    s.enable(1.4, False)
    s.enable(1.5, True)
    s.begin(1.5, MotionState.MOVING)  # a new press: the next correction
    assert s.state is MotionState.MOVING


def test_a_correction_cut_short_still_used_the_press() -> None:
    s = sup()
    s.enable(0.0, True)
    s.begin(0.0, MotionState.MOVING)
    s.stop(0.2)
    s.reset(0.3)
    with pytest.raises(MotionRefused, match='disabled'):
        s.begin(0.4, MotionState.MOVING)
    s.enable(0.4, False)  # after a reset the enable is released and pressed anew
    s.enable(0.4, True)
    s.begin(0.4, MotionState.MOVING)
    assert s.state is MotionState.MOVING


# ---------------------------------------------------------------- no restart without a press

#: The stopping events, each from a held enable at 0.0 s with motion under way, with what
#: the refreshes of that hold are refused with once it is over (after its reset, where it
#: needs one), and the state it leaves.
STOPPING_EVENTS = ('stop', 'stop, reset', 'e-stop, reset', 'fault, reset',
                   'couch state lost, reset', 'following error, reset')


def stopped_by(s: Supervisor, event: str, mode: MotionState) -> tuple[float, str]:
    """Enable at 0.0 s, begin ``mode``, then ``event`` while the enable is refreshed every
    0.2 s (ticks every 0.1 s). Returns the time it is over and the refusal's reason."""
    assert s.enable(0.0, True)[0]
    s.begin(0.0, mode)
    t = 0.1
    if event.startswith('stop'):
        s.stop(t)
        why = 'held since before the stop'
    elif event.startswith('e-stop'):
        s.estop(t)
        why = 'held since before the e-stop'
    elif event.startswith('fault'):
        s.fault(t, 'an outside fault')
        why = 'held since before the fault'
    elif event.startswith('couch state lost'):
        s.tick(t, 0.3)  # older than the state timeout (0.25 s)
        why = 'held since before the fault'
    else:
        s.tick(t, 0.01, np.array([0.0, 0.02, 0, 0, 0, 0]) if mode is MotionState.MOVING
               else None)
        if s.state is not MotionState.FAULT:  # tracking has no following-error watchdog
            s.fault(t, 'following error')
        why = 'held since before the fault'
    assert s.state not in ACTIVE_STATES
    until = 1.2 if event.endswith('reset') else 0.4  # past the e-stop's reset hold (1 s)
    while t < until - 1e-9:
        t = round(t + 0.1, 6)
        if round(t * 10) % 2 == 0:
            ok, message = s.enable(t, True)
            assert not ok, message
        s.tick(t, 0.01)
    if event.endswith('reset'):
        ok, message = s.reset(t)
        assert ok and s.state is MotionState.DISABLED, message
        assert message == 'reset: motion disabled until the enable is released and pressed again'
    return t, why


ACTIVE_STATES = (MotionState.IDLE, MotionState.MOVING, MotionState.TRACKING)
#: What a true after a lapse of the enable (0.5 s) is refused with.
LAPSED = ('the enable lapsed (not refreshed within 0.5 s: a lost link or a stopped client); '
          'release it and press it again')


@pytest.mark.parametrize('mode', [MotionState.MOVING, MotionState.TRACKING])
@pytest.mark.parametrize('event', STOPPING_EVENTS)
def test_a_refresh_of_an_enable_held_across_a_stopping_event_is_refused(
        event: str, mode: MotionState) -> None:
    s = sup()
    t, why = stopped_by(s, event, mode)
    left = s.state
    # The refreshes go on, every 0.2 s for 3 s (six enable timeouts): each is refused with
    # the reason and keeps the hold on; nothing may begin.
    for _ in range(15):
        t = round(t + 0.1, 6)
        s.tick(t, 0.01)
        t = round(t + 0.1, 6)
        ok, message = s.enable(t, True)
        assert not ok and why in message and 'release it and press it again' in message
        s.tick(t, 0.01)
        for begun in (MotionState.MOVING, MotionState.TRACKING):
            with pytest.raises(MotionRefused, match='motion not allowed'):
                s.begin(t, begun)
        assert s.state is left
    # The drive was reset by the first press and by the reset, if any; never by a refresh.
    assert list(s.drive_actions).count('reset') == (2 if event.endswith('reset') else 1)


@pytest.mark.parametrize('event', STOPPING_EVENTS)
def test_released_and_pressed_again_after_a_stopping_event_moves(event: str) -> None:
    s = sup()
    t, _ = stopped_by(s, event, MotionState.MOVING)
    assert s.enable(t + 0.05, False)[0]
    ok, message = s.enable(t + 0.1, True)
    assert ok and s.state is MotionState.IDLE, message
    assert s.drive_actions[-1] == 'reset'
    s.begin(t + 0.1, MotionState.MOVING)  # a new press: a correction of its own
    assert s.state is MotionState.MOVING


@pytest.mark.parametrize('event', STOPPING_EVENTS)
def test_let_go_longer_than_the_timeout_then_released_and_pressed_after_a_stopping_event_moves(
        event: str) -> None:
    """Not refreshed longer than the timeout, the hold held across a stopping event lapses;
    a lapse is no release (issue 32: it was, and the next true a press), so its trues stay
    refused, now for the lapse, until a false; the true after the false moves."""
    s = sup()
    t, _ = stopped_by(s, event, MotionState.TRACKING)
    # Not refreshed: the hold lapses once a tick finds it older than the timeout (0.5 s).
    t = round(t + 0.1, 6)
    s.tick(t, 0.01)
    assert not s.enable(t, True)[0]  # still held: refused, and the hold goes on from here
    last_refresh = t
    while t < last_refresh + 0.6 - 1e-9:
        t = round(t + 0.1, 6)
        s.tick(t, 0.01)
    ok, message = s.enable(t, True)
    assert not ok and message == LAPSED, message
    assert s.state is not MotionState.IDLE
    assert s.enable(t, False)[0]
    ok, message = s.enable(t, True)
    assert ok and s.state is MotionState.IDLE, message
    s.begin(t, MotionState.TRACKING)
    assert s.state is MotionState.TRACKING


def test_a_gap_seen_by_no_tick_is_no_release() -> None:
    """The watchdog tick finds a lapsed enable: a node held up between two refreshes (no
    tick between them) does not take the late refresh for a press, nor for a lapse; the
    refreshes sent meanwhile may still be on their way in. Once a tick finds the lapse, its
    trues are refused until a false (issue 32: the true after the lapse was a press)."""
    s = sup()
    s.enable(0.0, True)
    s.begin(0.0, MotionState.TRACKING)
    s.estop(0.1)
    for t in (0.3, 0.5, 0.7, 0.9, 1.1):
        s.enable(t, True)
        s.tick(t, 0.01)
    assert s.reset(1.1)[0]
    ok, message = s.enable(2.0, True)  # 0.9 s after the last refresh, and no tick between
    assert not ok and 'held since before the e-stop' in message
    s.tick(2.05, 0.01)
    assert not s.enable(2.1, True)[0]
    s.tick(2.7, 0.01)  # this tick finds the enable lapsed
    assert s.enable(2.8, True) == (False, LAPSED)
    s.enable(2.85, False)
    assert s.enable(2.9, True)[0] and s.state is MotionState.IDLE


def test_an_enable_pressed_during_an_estop_and_held_through_its_reset_is_refused() -> None:
    """A reset must not start the couch: a press while the e-stop is latched, held on until
    a reset (a second operator's), does not enable; released and pressed after it does."""
    s = sup()
    s.enable(0.0, True)
    s.estop(0.1)
    s.enable(0.2, False)
    t = 0.2
    while t < 1.2 - 1e-9:
        t = round(t + 0.1, 6)
        if round(t * 10) % 2 == 0:
            ok, message = s.enable(t, True)
            assert not ok and message == ('e-stop latched: reset first, then release the '
                                          'enable and press it again')
        s.tick(t, 0.01)
    assert s.reset(t)[0]
    ok, message = s.enable(t + 0.1, True)
    assert not ok and message == ('the enable was pressed during the e-stop and held since: '
                                  'release it and press it again')
    assert s.state is MotionState.DISABLED
    s.enable(t + 0.2, False)
    assert s.enable(t + 0.3, True)[0] and s.state is MotionState.IDLE


def test_a_stop_while_held_is_left_only_by_a_new_press_a_reset_disables() -> None:
    s = sup()
    s.enable(0.0, True)
    s.begin(0.0, MotionState.TRACKING)
    s.stop(0.1)
    ok, message = s.enable(0.2, True)
    assert not ok and message == ('the enable has been held since before the stop: release it '
                                  'and press it again')
    ok, message = s.reset(0.3)
    assert ok and s.state is MotionState.DISABLED
    assert not s.enable(0.4, True)[0]  # the reset did not make the refresh a press
    s.enable(0.5, False)
    assert s.enable(0.6, True)[0] and s.state is MotionState.IDLE


# ---------------------------------------------------------------- a lapse is no release


def refused_for_the_lapse(s: Supervisor, t: float) -> None:
    """A true at ``t`` is refused for the lapse and changes nothing: no press (no state
    change, no drive reset), no refresh (the hold stays off), the lapse stands."""
    state, reason, actions = s.state, s.reason, list(s.drive_actions)
    assert s.enable(t, True) == (False, LAPSED)
    assert (s.state, s.reason, list(s.drive_actions)) == (state, reason, actions)
    assert not s.enable_held and s.lapsed == LAPSED
    for mode in (MotionState.MOVING, MotionState.TRACKING):
        with pytest.raises(MotionRefused, match='motion not allowed'):
            s.begin(t, mode)


@pytest.mark.parametrize('mode', [MotionState.MOVING, MotionState.TRACKING])
def test_a_lapse_while_moving_soft_stops_and_the_trues_after_it_are_refused(
        mode: MotionState) -> None:
    """Issue 32: the link cut while the operator holds the pendant; when it returns, the
    pendant's refreshes arrive. They are no press: refused, until a false and a true."""
    s = sup()
    assert s.enable(0.0, True)[0]
    s.begin(0.0, mode)
    s.drive_actions.clear()
    s.tick(0.4, 0.01)
    assert s.state is mode
    s.tick(0.6, 0.01)  # no refresh since 0.0 s: lapsed
    assert s.state is MotionState.DISABLED
    assert s.reason == 'enable not refreshed within 0.5 s'
    assert list(s.drive_actions) == ['stop']
    t = 0.6
    for _ in range(20):  # the refreshes after the link is back, every 0.1 s for 2 s
        t = round(t + 0.1, 6)
        refused_for_the_lapse(s, t)
        s.tick(t, 0.01)
    assert list(s.drive_actions) == ['stop']  # no reset of the drive: nothing restarts
    assert s.enable(t + 0.1, False)[0]
    assert s.lapsed is None
    ok, message = s.enable(t + 0.2, True)
    assert ok and s.state is MotionState.IDLE, message
    assert list(s.drive_actions) == ['stop', 'reset']
    s.begin(t + 0.2, MotionState.MOVING)  # a new press: a correction of its own
    assert s.state is MotionState.MOVING


def test_a_lapse_while_idle_disables_until_released_and_pressed() -> None:
    s = sup()
    assert s.enable(0.0, True)[0]
    s.enable(0.3, True)
    s.tick(0.7, 0.01)
    assert s.state is MotionState.IDLE  # refreshed at 0.3 s: held until 0.8 s
    s.tick(0.81, 0.01)
    assert s.state is MotionState.DISABLED and 'not refreshed within 0.5 s' in s.reason
    assert s.drive_actions[-1] == 'stop'
    refused_for_the_lapse(s, 0.9)
    s.enable(1.0, False)
    assert s.enable(1.1, True)[0] and s.state is MotionState.IDLE


@pytest.mark.parametrize('event', STOPPING_EVENTS)
def test_a_hold_refused_across_a_stopping_event_that_lapses_stays_refused_until_a_false(
        event: str) -> None:
    """A hold already refused (held since before a stopping event) that lapses is refused
    for the lapse from then on, after a reset too, until a false."""
    s = sup()
    t, why = stopped_by(s, event, MotionState.TRACKING)
    ok, message = s.enable(t, True)
    assert not ok and why in message
    s.tick(round(t + 0.6, 6), 0.01)  # not refreshed since t: lapsed
    assert s.lapsed == LAPSED and s.held_across is None
    t = round(t + 0.6, 6)
    for _ in range(10):
        t = round(t + 0.1, 6)
        refused_for_the_lapse(s, t)
        s.tick(t, 0.01)
    if s.state is MotionState.STOPPED:
        ok, message = s.reset(t)
        assert ok and message == ('reset: motion disabled until the enable is released and '
                                  'pressed again')
    refused_for_the_lapse(s, t)  # a reset does not end the lapse
    s.enable(t + 0.05, False)
    ok, message = s.enable(t + 0.1, True)
    assert ok and s.state is MotionState.IDLE, message


def test_a_lapse_while_disabled_is_refused_until_a_false() -> None:
    """A hold refused for want of couch state lapses too: no true after it is a press."""
    s = sup()
    assert not s.enable(0.0, True, state_ok=False)[0]
    s.tick(0.6, None)
    assert s.state is MotionState.DISABLED and s.lapsed == LAPSED
    refused_for_the_lapse(s, 0.7)
    assert not s.drive_actions
    s.enable(0.8, False)
    assert s.enable(0.9, True)[0] and s.state is MotionState.IDLE


def test_a_lapse_during_an_estop_is_refused_before_the_estop() -> None:
    s = sup()
    s.enable(0.0, True)
    s.estop(0.1)
    s.tick(0.6, 0.01)
    assert s.lapsed == LAPSED
    refused_for_the_lapse(s, 0.7)
    s.enable(0.8, False)
    ok, message = s.enable(0.9, True)  # a press, but during the e-stop: refused for it
    assert not ok and message.startswith('e-stop latched')
    assert s.lapsed is None


def test_the_first_true_ever_is_a_press() -> None:
    s = sup()
    assert s.lapsed is None and not s.enable_held
    ok, message = s.enable(0.0, True)
    assert ok and s.state is MotionState.IDLE, message
    assert list(s.drive_actions) == ['reset']


def test_a_true_refused_for_the_lapse_neither_refreshes_nor_clears_it() -> None:
    """The trues after a lapse do not start a hold: were they a refresh, a tick between
    them would find no lapse, and were they a press the couch would move."""
    s = sup()
    s.enable(0.0, True)
    s.tick(0.6, 0.01)
    t = 0.6
    for _ in range(12):  # 0.05 s apart, well within the timeout, for 0.6 s
        t = round(t + 0.05, 6)
        refused_for_the_lapse(s, t)
        s.tick(t, 0.01)
    assert s.held_until_s == 0.5  # the last refresh taken, at 0.0 s
    ok, message = s.reset(t)
    assert ok and message == 'nothing to reset (disabled)'
    refused_for_the_lapse(s, t)


# ---------------------------------------------------------------- the couch's response


def _move(distance_m: float = 0.01) -> JointMove:
    return JointMove(np.zeros(6), np.full(6, distance_m), np.full(6, 0.02), np.full(6, 0.07))


def test_response_without_lag_is_the_trajectory() -> None:
    move = _move()
    assert move.response_s(0.0, 0.01) == move.duration_s


def test_response_of_a_lagging_couch() -> None:
    move = _move()
    # A first-order lag of time constant τ behind the profile: the closer the tolerance and
    # the slower the couch, the later it is there; and never before the trajectory ends.
    fast, slow = move.response_s(0.1, 0.01), move.response_s(0.3, 0.01)
    assert move.duration_s < fast < slow
    assert move.response_s(0.3, 0.001) > slow
    # After the profile the lag decays as exp(-t/τ): a tenth of the fraction costs τ·ln 10.
    assert move.response_s(0.3, 0.001) - slow == pytest.approx(0.3 * math.log(10.0), abs=2e-3)


@pytest.mark.parametrize('distance_m', [0.0005, 0.01, 0.08])  # triangular and cruising
def test_the_profile_at_many_times_is_the_profile_at_each(distance_m: float) -> None:
    move = _move(distance_m)
    t = np.linspace(-0.5, move.duration_s + 0.5, 2001)
    assert move.fractions(t) == pytest.approx([move.fraction(x) for x in t], abs=1e-15)


def test_response_of_a_lagging_couch_solved_step_by_step() -> None:
    # The filter over the whole profile is the recursion y += (s − y)(1 − e^(−h/τ)) stepped
    # one millisecond at a time, then the closed-form decay.
    move, tau, fraction, h = _move(0.03), 0.27, 0.01, 1e-3
    y, k = 0.0, 0
    while k * h < move.duration_s:
        s = move.fraction((k + 0.5) * h)
        y = s + (y - s) * math.exp(-h / tau)
        k += 1
    expected = k * h + tau * math.log((1.0 - y) / fraction)
    assert move.response_s(tau, fraction, h) == pytest.approx(expected, abs=1e-12)


def test_response_of_no_move_is_zero() -> None:
    assert JointMove(np.zeros(6), np.zeros(6), np.full(6, 0.02), np.full(6, 0.07)
                     ).response_s(0.27, 0.01) == 0.0


@pytest.mark.parametrize(('tau', 'fraction', 'step', 'match'), [
    (-0.1, 0.01, 1e-3, 'time constant'), (math.nan, 0.01, 1e-3, 'time constant'),
    (0.1, 0.0, 1e-3, 'fraction'), (0.1, 1.5, 1e-3, 'fraction'), (0.1, 0.01, 0.0, 'step')])
def test_response_refuses_bad_arguments(tau: float, fraction: float, step: float,
                                        match: str) -> None:
    with pytest.raises(SettingsError, match=match):
        _move().response_s(tau, fraction, step)


def test_hexapod_prediction_includes_the_couch_response() -> None:
    kin = load_model('hexapod')
    correction = pose_from_correction([0.004, -0.012, 0.006], np.radians([1.5, 0.4, -0.6]))
    plain = CorrectionPlanner(kin, kin.velocity_limits, kin.acceleration_limits).plan(
        correction, np.eye(4), np.zeros(6), 0.0)
    lagging = CorrectionPlanner(kin, kin.velocity_limits, kin.acceleration_limits,
                                response_time_constant_s=MOVE_RESPONSE_TIME_CONSTANT_S['hexapod']
                                ).plan(correction, np.eye(4), np.zeros(6), 0.0)
    assert plain.predicted_s == plain.move.duration_s
    # 2.41 s against the trajectory's 1.58 s; the simulated couch settles at 2.54 s
    # (couch_sim/test/test_reproduction.py checks the plant against the prediction).
    assert lagging.predicted_s == pytest.approx(2.406, abs=0.01)
    assert lagging.describe(kin.joint_names, kin.joint_units)['predicted_move_time_s'] == \
        f'{lagging.predicted_s:.3f}'
