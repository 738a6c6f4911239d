"""Predictors: exact on signals they model, irregular sample times, refusals, comparison."""

from __future__ import annotations

import math

import numpy as np
import pytest

from couch_controller.prediction import (
    HoldPredictor,
    PatternPredictor,
    RidgePredictor,
    VelocityPredictor,
    make_predictor,
    predictor_name,
)


def breathing(t: np.ndarray) -> np.ndarray:
    """A 0.25 Hz breathing-like signal (with a harmonic) in three axes, m."""
    s = np.sin(2 * math.pi * 0.25 * t) + 0.3 * np.sin(2 * math.pi * 0.5 * t + 0.4)
    return np.column_stack([0.001 * s, 0.005 * s, 0.002 * s])


def forecast_rms(predictor, t: np.ndarray, x: np.ndarray, horizon_s: float, after_s: float) -> float:
    errors = []
    for ti, xi in zip(t, x):
        predictor.update(float(ti), xi)
        if ti > after_s:
            truth = breathing(np.array([ti + horizon_s]))[0]
            errors.append(predictor.predict(ti + horizon_s) - truth)
    return float(np.sqrt((np.array(errors) ** 2).sum(axis=1).mean()))


@pytest.mark.parametrize(('kind', 'fraction'), [('ridge', 0.4), ('pattern', 0.1)])
def test_learned_predictors_beat_holding_on_irregular_samples(kind: str, fraction: float) -> None:
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(1 / 30, 1 / 5, 900))  # imaging at 5-30 Hz, irregular
    x = breathing(t)
    hold = forecast_rms(HoldPredictor(), t, x, 0.3, 40.0)
    learned = forecast_rms(make_predictor(kind), t, x, 0.3, 40.0)
    assert learned < fraction * hold


def test_velocity_predictor_is_exact_on_a_ramp() -> None:
    p = VelocityPredictor(window_s=0.5)
    for k in range(10):
        p.update(0.1 * k, np.array([1.0, 2.0, 3.0]) * 0.1 * k)
    assert p.predict(1.2) == pytest.approx([1.2, 2.4, 3.6])


def test_hold_and_zero_before_any_sample() -> None:
    for kind in ('none', 'velocity', 'ridge', 'pattern'):
        p = make_predictor(kind)
        assert p.last_time_s is None
        assert p.predict(1.0) == pytest.approx([0.0, 0.0, 0.0])


@pytest.mark.parametrize('kind', ['none', 'velocity', 'ridge', 'pattern'])
def test_bad_measurements_are_refused_and_change_nothing(kind: str) -> None:
    p = make_predictor(kind)
    p.update(1.0, np.array([0.001, 0.002, 0.003]))
    with pytest.raises(ValueError, match='non-finite'):
        p.update(1.1, np.array([np.nan, 0.0, 0.0]))
    if kind != 'none':
        with pytest.raises(ValueError, match='not after the last one'):
            p.update(0.5, np.array([0.0, 0.0, 0.0]))
    assert p.predict(1.0) == pytest.approx([0.001, 0.002, 0.003])
    assert p.last_time_s == 1.0


def test_unknown_predictor() -> None:
    with pytest.raises(ValueError, match="unknown predictor 'kalman'; known: none, velocity"):
        make_predictor('kalman')


def test_hold_is_an_alias_of_none() -> None:
    assert predictor_name('hold') == 'none'
    assert isinstance(make_predictor('hold'), HoldPredictor)
    assert isinstance(make_predictor('none'), HoldPredictor)


def test_ridge_refits_periodically() -> None:
    p = RidgePredictor()
    t = np.arange(0.0, 30.0, 0.2)
    for ti, xi in zip(t, breathing(t)):
        p.update(float(ti), xi)
    assert p.trained and p.fits >= 10
    q = PatternPredictor()
    for ti, xi in zip(t, breathing(t)):
        q.update(float(ti), xi)
    assert q.trained


@pytest.mark.parametrize('kind', ['ridge', 'pattern'])
def test_before_training_the_straight_line_is_extrapolated_by_at_most_the_fallback_horizon(
        kind: str) -> None:
    p = make_predictor(kind)
    for k in range(10):  # 1 s of a ramp: far less history than training needs
        p.update(0.1 * k, np.array([1.0, 2.0, 3.0]) * 0.1 * k)
    assert not p.trained
    capped = p.settings.fallback_horizon_s
    assert capped == pytest.approx(0.2)
    expected = np.array([1.0, 2.0, 3.0]) * (0.9 + capped)
    assert p.predict(0.9 + 0.1) == pytest.approx(np.array([1.0, 2.0, 3.0]) * 1.0)
    assert p.predict(0.9 + 0.6) == pytest.approx(expected)


@pytest.mark.parametrize('kind', ['ridge', 'pattern', 'adaptive'])
def test_a_refit_waits_for_maintain_or_else_for_the_next_update(kind: str) -> None:
    t = np.arange(0.0, 30.0, 0.2)
    x = breathing(t)

    def fits(p: object) -> int:
        experts = getattr(p, 'experts', [p])
        return sum(getattr(e, 'fits', 0) for e in experts)

    # Called: each refit runs in maintain(), none in update().
    p = make_predictor(kind)
    maintained = 0
    for ti, xi in zip(t, x):
        before = fits(p)
        p.update(float(ti), xi)
        assert fits(p) == before  # the update did no refit
        while p.maintain():
            maintained += 1
        assert not p.maintain()  # nothing left
    assert maintained > 10 and fits(p) == maintained
    # Never called: the next update does the refit left due, so it is one sample late.
    q = make_predictor(kind)
    for ti, xi in zip(t, x):
        q.update(float(ti), xi)
    assert abs(fits(q) - fits(p)) <= 2 and fits(q) > 10


def test_the_tracking_loop_refits_on_a_tick_without_a_measurement() -> None:
    from couch_controller.tracking import TrackingOptions, make_tracking
    controller = make_tracking(TrackingOptions(predictor='ridge'))
    predictor = controller.predictor
    assert isinstance(predictor, RidgePredictor)
    for ti in np.arange(0.0, 20.0, 0.2):
        controller.measurement(float(ti), breathing(np.array([ti]))[0])
        before = predictor.fits
        controller.reference(float(ti))          # the tick that brought it: no refit
        assert predictor.fits == before
        controller.reference(float(ti) + 0.01)   # the next tick: the refit, if one is due
        assert not predictor.maintain()          # nothing left for later
    assert predictor.fits > 5
