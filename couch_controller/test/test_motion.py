"""Joint moves, keep-out zones, the motion state machine and correction planning."""

from __future__ import annotations

import math

import numpy as np
import pytest

from couch_controller.correction import CorrectionPlanner, CorrectionRejected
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
    s = sup()
    s.enable(0.0, True)
    s.estop(0.1)
    assert s.state is MotionState.ESTOP and s.drive_actions[-1] == 'estop'
    assert not s.enable(0.2, True)[0]
    ok, message = s.reset(0.35)  # 0.25 s after the e-stop: within the hold (1 s)
    assert not ok and 'e-stop 0.2 s ago' in message and s.state is MotionState.ESTOP
    assert s.drive_actions[-1] == 'estop'
    assert s.reset(1.1)[0] and s.state is MotionState.DISABLED
    assert s.drive_actions[-1] == 'reset'
    assert s.enable(1.2, True)[0] and s.state is MotionState.IDLE


def test_watchdogs_fault() -> None:
    s = sup()
    s.enable(0.0, True)
    s.begin(0.0, MotionState.MOVING)
    s.tick(0.1, 0.5)
    assert s.state is MotionState.FAULT and 'couch state not arriving' in s.reason
    assert not s.reset(0.2, state_ok=False)[0]
    assert s.reset(0.3, state_ok=True)[0]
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
    s.enable(0.4, True)  # after a reset the enable is pressed anew
    s.begin(0.4, MotionState.MOVING)
    assert s.state is MotionState.MOVING
