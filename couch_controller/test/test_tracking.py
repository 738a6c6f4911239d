"""Tracking controller and latency estimation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from couch_controller.prediction import HoldPredictor
from couch_controller.tracking import LagEstimator, LoopGuard, TrackingController, direction_axes


def test_directions() -> None:
    assert direction_axes(['vertical', 'lateral']) == (0, 2)
    with pytest.raises(ValueError, match='unknown tracking direction'):
        direction_axes(['up'])
    with pytest.raises(ValueError, match='repeated'):
        direction_axes(['vertical', 'vertical'])
    with pytest.raises(ValueError, match='at least one'):
        direction_axes([])


def test_reference_moves_against_the_tumour_in_tracked_directions_only() -> None:
    baseline = np.eye(4)
    baseline[:3, 3] = [0.01, 0.02, 0.03]
    ctl = TrackingController(HoldPredictor(), ('longitudinal', 'vertical'), lag_s=0.2,
                             estimate_lag=False, baseline=baseline)
    ctl.measurement(1.0, np.array([0.001, 0.002, -0.003]))
    ref = ctl.reference(1.05)
    assert ref[:3, 3] == pytest.approx([0.01, 0.018, 0.033])
    measured = ref.copy()
    assert ctl.tracking_error_m(np.array([0.001, 0.002, -0.003]), measured) == \
        pytest.approx([0.001, 0.0, 0.0])
    assert not ctl.is_stale(1.5) and ctl.is_stale(2.5)


def test_lag_estimator_finds_a_pure_delay() -> None:
    est = LagEstimator(initial_s=0.0)
    t = np.arange(0.0, 20.0, 0.01)
    ref = np.column_stack([np.zeros_like(t), 0.005 * np.sin(2 * np.pi * 0.25 * t), np.zeros_like(t)])
    delayed = np.column_stack([np.zeros_like(t), 0.005 * np.sin(2 * np.pi * 0.25 * (t - 0.173)),
                               np.zeros_like(t)])
    for k in range(t.size):
        est.observe(t[k], ref[k], delayed[k])
    assert est.estimate_s == pytest.approx(0.173, abs=0.005)
    assert est.updates > 0


def test_lag_estimator_holds_without_motion() -> None:
    est = LagEstimator(initial_s=0.2)
    for k in range(2000):
        est.observe(k * 0.01, np.zeros(3), np.full(3, 1e-6))
    assert est.estimate_s == 0.2 and est.updates == 0
    with pytest.raises(ValueError, match='initial lag'):
        LagEstimator(initial_s=float('nan'))


class _Clock:
    """A predictor whose forecast is the time asked for, on every axis (to read the lead)."""

    last_time_s = 0.0

    def update(self, t_s: float, position_m: np.ndarray) -> None:
        self.last_time_s = t_s

    def predict(self, t_s: float) -> np.ndarray:
        return np.full(3, t_s)


@pytest.mark.parametrize('fraction', [0.0, 0.85, 1.0])
def test_forecast_is_asked_for_the_lead_fraction_of_the_lag_ahead(fraction: float) -> None:
    ctl = TrackingController(_Clock(), ('vertical',), lag_s=0.2, estimate_lag=False,
                             lead_fraction=fraction)
    assert ctl.offset_m(10.0)[2] == pytest.approx(-(10.0 + fraction * 0.2))
    assert ctl.offset_m(10.0)[0] == 0.0  # lateral not tracked


@pytest.mark.parametrize('fraction', [-0.1, 2.0, math.nan])
def test_a_lead_fraction_out_of_range_is_refused(fraction: float) -> None:
    with pytest.raises(ValueError, match='lead fraction'):
        TrackingController(_Clock(), lead_fraction=fraction)


# ---------------------------------------------------------------- the loop guard


def _guarded_run(correction: str, memory_s: float = 10.0, seconds: float = 60.0,
                 t1_s: float = 0.3, guarded: bool = True,
                 model_t1_s: float | None = None) -> tuple[LoopGuard, float, float]:
    """A couch that is exactly the guard's model (first-order lag T1, no zero) tracking a
    sine imaged at 5 Hz, commanded hold + w·δ with a ``good`` correction (the hold
    reference's own lag made up: minus the true position 0.3 s ahead) or a ``bad`` one (its
    opposite). Returns the guard and the e_RMS of the guarded loop and of holding, m."""
    guard = LoopGuard(memory_s, warmup_s=10.0)
    dt, t1 = 0.01, np.full(3, t1_s if model_t1_s is None else model_t1_s)
    a = math.exp(-dt / t1_s)

    def tumour(t: float) -> np.ndarray:
        return np.array([0.0, 0.01 * math.sin(2 * math.pi * 0.25 * t), 0.0])

    couch = np.zeros(3)
    couch_hold = np.zeros(3)
    command = command_hold = np.zeros(3)
    last = tumour(0.0)
    errors, errors_hold = [], []
    for k in range(int(seconds / dt)):
        t = k * dt
        if k % 20 == 0:  # a 5 Hz sample, arrived at once
            last = tumour(t)
            guard.measurement(t, last)
            errors.append(last + couch)
            errors_hold.append(last + couch_hold)
        held = -last
        ideal = -tumour(t + t1_s)
        delta = (ideal - held) if correction == 'good' else -(ideal - held)
        command = held + (guard.weight if guarded else 1.0) * delta
        command_hold = held
        guard.tick(t, held, (1.0 - guard.weight) * delta, command, couch, t1, np.zeros(3))
        couch = a * couch + (1 - a) * command
        couch_hold = a * couch_hold + (1 - a) * command_hold
    def rms(e: list[np.ndarray]) -> float:
        return float(np.sqrt((np.array(e[len(e) // 2:]) ** 2).sum(axis=1).mean()))
    return guard, rms(errors), rms(errors_hold)


def test_the_guard_keeps_a_correction_that_helps() -> None:
    guard, guarded, held = _guarded_run('good')
    assert guard.weight[1] > 0.9
    assert guarded < 0.5 * held


def test_the_guard_drops_a_correction_that_harms_and_tracks_as_well_as_holding() -> None:
    guard, guarded, held = _guarded_run('bad')
    assert guard.weight[1] < 0.1
    assert guarded < 1.05 * held
    # Without the guard the same correction makes it much worse.
    _, unguarded, _ = _guarded_run('bad', guarded=False)
    assert unguarded > 1.5 * held


def test_the_guard_leans_to_the_measured_loop_as_far_as_its_model_misses_the_couch() -> None:
    exact, _, _ = _guarded_run('bad')
    assert exact._residual[1] < 1e-3 * exact._energy[1]  # the model is the couch
    # A model three times slower than the couch: what it misses of the couch's motion
    # counts as uncertainty in its estimate of holding, and the weight stays higher.
    wrong, _, _ = _guarded_run('bad', model_t1_s=1.0)
    assert wrong._residual[1] > wrong._energy[1]
    assert wrong.weight[1] > exact.weight[1] + 0.3


def test_the_guard_weight_is_one_in_its_warm_up_and_within_zero_and_one() -> None:
    guard, _, _ = _guarded_run('bad', memory_s=30.0, seconds=9.9)
    assert np.all(guard.weight == 1.0)  # within its warm-up of 10 s
    guard, _, _ = _guarded_run('bad', seconds=30.0)
    assert np.all((guard.weight >= 0.0) & (guard.weight <= 1.0))


def test_the_guard_scores_a_sample_once_the_ticks_cover_it_and_ignores_old_ones() -> None:
    guard = LoopGuard(5.0, warmup_s=0.0)
    zero = np.zeros(3)
    for k in range(10):
        guard.tick(k * 0.01, zero, zero, zero, zero, np.full(3, 0.3), zero)
    guard.measurement(0.15, np.ones(3))  # ahead of the ticks: waits
    assert guard._pending and guard._last_sample_s is None
    guard.measurement(-1.0, np.ones(3))  # before the history: ignored
    assert guard._last_sample_s is None
    for k in range(10, 20):
        guard.tick(k * 0.01, zero, zero, zero, zero, np.full(3, 0.3), zero)
    assert not guard._pending and guard._last_sample_s == 0.15
    guard.measurement(0.1, np.ones(3))  # older than the last scored: ignored
    assert guard._last_sample_s == 0.15
    guard.tick(0.05, zero, np.ones(3), zero, zero, np.full(3, 0.3), zero)  # a tick back in time
    assert guard._history.newest_t == pytest.approx(0.19)


@pytest.mark.parametrize('memory_s, warmup_s', [(0.0, 0.0), (-1.0, 0.0), (math.nan, 0.0),
                                                (math.inf, 0.0), (10.0, -1.0), (10.0, math.nan)])
def test_guard_settings_out_of_range_are_refused(memory_s: float, warmup_s: float) -> None:
    with pytest.raises(ValueError, match='guard (memory|warm-up)'):
        LoopGuard(memory_s, warmup_s)


def test_the_controller_commands_hold_plus_the_weighted_correction() -> None:
    ctl = TrackingController(_Clock(), ('vertical',), lag_s=0.2, estimate_lag=False,
                             lead_fraction=1.0, guard=LoopGuard(10.0))
    ctl.measurement(10.0, np.full(3, 0.004))
    full = -(10.5 + 0.2)
    assert ctl.offset_m(10.5)[2] == pytest.approx(full)
    ctl.guard.weight = np.array([1.0, 1.0, 0.25])
    assert ctl.offset_m(10.5)[2] == pytest.approx(-0.004 + 0.25 * (full + 0.004))
    ctl.guard.weight = np.zeros(3)
    assert ctl.offset_m(10.5)[2] == pytest.approx(-0.004)  # holding the newest position
    assert ctl.offset_m(10.5)[0] == 0.0


def test_a_new_baseline_restarts_the_guards_ticks_but_keeps_its_weight() -> None:
    ctl = TrackingController(_Clock(), ('vertical',), lag_s=0.2, estimate_lag=False,
                             guard=LoopGuard(10.0))
    assert ctl.guard is not None
    for k in range(50):
        now = 10.0 + 0.01 * k
        ctl.measurement(now, np.full(3, 0.001))
        ref = ctl.reference(now)
        ctl.observe(now, ref, ref)
    ctl.guard.weight = np.array([1.0, 1.0, 0.5])
    ctl.guard.measurement(20.0, np.zeros(3))  # waits for ticks that cover it
    moved = np.eye(4)
    moved[:3, 3] = [0.0, 0.0, 0.02]
    ctl.set_baseline(moved)
    assert len(ctl.guard._history) == 0 and not ctl.guard._pending
    assert ctl.guard.weight[2] == 0.5
