"""The adaptive predictor, the glitch guard, the response inverse and make_tracking."""

from __future__ import annotations

import math

import numpy as np
import pytest

from couch_controller.errors import MeasurementError, SettingsError
from couch_controller.prediction import (
    AdaptivePredictor,
    AdaptiveSettings,
    HoldPredictor,
    PatternPredictor,
    PatternSettings,
    make_predictor,
)
from couch_controller.tracking import ResponseInverse, TrackingOptions, make_tracking


def breathing(t: np.ndarray) -> np.ndarray:
    s = np.sin(2 * math.pi * 0.25 * t) + 0.3 * np.sin(2 * math.pi * 0.5 * t + 0.4)
    return np.column_stack([0.001 * s, 0.005 * s, 0.002 * s])


def errors_at(predictor, t: np.ndarray, x: np.ndarray, horizon_s: float, truth) -> np.ndarray:
    out = []
    for ti, xi in zip(t, x):
        predictor.update(float(ti), xi)
        predictor.predict(ti + horizon_s)  # the horizon the controller asks for
        out.append(predictor.predict(ti + horizon_s) - truth(ti + horizon_s))
    return np.array(out)


def test_on_breathing_the_learned_experts_take_over_from_holding() -> None:
    t = np.arange(0.0, 120.0, 0.2)
    x = breathing(t)
    adaptive = AdaptivePredictor()
    err = errors_at(adaptive, t, x, 0.3, lambda s: breathing(np.array([s]))[0])
    hold = errors_at(HoldPredictor(), t, x, 0.3, lambda s: breathing(np.array([s]))[0])
    late = t > 60.0
    rms = float(np.sqrt((err[late] ** 2).sum(axis=1).mean()))
    rms_hold = float(np.sqrt((hold[late] ** 2).sum(axis=1).mean()))
    assert rms < 0.2 * rms_hold
    assert adaptive.weights[adaptive.names.index('none')] < 0.05
    assert adaptive.weights.sum() == pytest.approx(1.0)


def test_on_noise_holding_keeps_its_weight_and_the_forecast_is_not_worse() -> None:
    """White noise about a fixed position: nothing forecasts it, and extrapolating it only
    adds error; the blend stays near holding (within 10 % of its error)."""
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 120.0, 0.2)
    x = rng.normal(0.0, 3e-4, (t.size, 3))
    times = t[:-2]
    adaptive, hold = AdaptivePredictor(), HoldPredictor()
    e_a, e_h = [], []
    for i, ti in enumerate(times):
        for p in (adaptive, hold):
            p.update(float(ti), x[i])
        adaptive.predict(ti + 0.4)
        e_a.append(adaptive.predict(ti + 0.4) - x[i + 2])
        e_h.append(hold.predict(ti + 0.4) - x[i + 2])
    late = times > 30.0
    rms_a = float(np.sqrt((np.array(e_a)[late] ** 2).sum(axis=1).mean()))
    rms_h = float(np.sqrt((np.array(e_h)[late] ** 2).sum(axis=1).mean()))
    assert rms_a < 1.1 * rms_h


def test_a_single_wild_sample_is_followed_but_not_extrapolated() -> None:
    t = np.arange(0.0, 60.0, 0.2)
    x = breathing(t)
    adaptive = AdaptivePredictor()
    for ti, xi in zip(t, x):
        adaptive.update(float(ti), xi)
        adaptive.predict(ti + 0.3)
    glitch_t = t[-1] + 0.2
    wild = breathing(np.array([glitch_t]))[0] + np.array([0.0, -0.0054, 0.0])
    adaptive.update(float(glitch_t), wild)
    assert adaptive.guarded and adaptive.glitches == 1
    # Held at the wild sample, whatever the horizon: not thrown beyond it.
    for h in (0.0, 0.2, 0.5, 1.0):
        assert np.allclose(adaptive.predict(glitch_t + h), wild)
    # The next sample back on the breathing: forecasting resumes.
    back_t = glitch_t + 0.2
    adaptive.update(float(back_t), breathing(np.array([back_t]))[0])
    assert not adaptive.guarded and adaptive.dropped == 1
    ahead = adaptive.predict(back_t + 0.3)
    assert np.linalg.norm(ahead - breathing(np.array([back_t + 0.3]))[0]) < 0.3e-3


def test_a_lasting_step_is_followed_after_one_sample() -> None:
    """A real transient (a step that stays) is guarded for one sample only."""
    adaptive = AdaptivePredictor()
    t = np.arange(0.0, 40.0, 0.2)
    x = breathing(t)
    for ti, xi in zip(t, x):
        adaptive.update(float(ti), xi)
    step = np.array([0.0, 0.008, 0.0])
    for k in range(1, 6):
        tk = t[-1] + 0.2 * k
        adaptive.update(float(tk), breathing(np.array([tk]))[0] + step)
        if k == 1:
            assert adaptive.guarded
        else:
            assert not adaptive.guarded
    assert adaptive.glitches == 1 and adaptive.dropped == 0
    assert adaptive.predict(t[-1] + 1.0)[1] == pytest.approx(
        breathing(np.array([t[-1] + 1.0]))[0][1] + 0.008, abs=1.5e-3)


@pytest.mark.parametrize('bad', [(float('nan'), [0, 0, 0]), (1.0, [0, float('inf'), 0]),
                                 (0.5, [0, 0, 0]), (0.4, [0, 0, 0])])
def test_bad_measurements_are_refused_and_change_nothing(bad) -> None:
    adaptive = AdaptivePredictor()
    for ti in np.arange(0.0, 0.6, 0.1):
        adaptive.update(float(ti), breathing(np.array([ti]))[0])
    before = adaptive.predict(0.8).copy()
    weights = adaptive.weights.copy()
    with pytest.raises(MeasurementError):
        adaptive.update(bad[0], np.array(bad[1], dtype=float))
    assert np.array_equal(adaptive.predict(0.8), before)
    assert np.array_equal(adaptive.weights, weights)


@pytest.mark.parametrize('options', [dict(experts=('adaptive',)), dict(experts=('none', 'none')),
                                     dict(experts=('nonsense',)), dict(memory_s=0.0),
                                     dict(horizon_step_s=2.0), dict(bogus=1)])
def test_invalid_adaptive_settings_are_refused(options) -> None:
    with pytest.raises(SettingsError):
        make_predictor('adaptive', **options)


def test_holding_is_always_an_expert() -> None:
    adaptive = AdaptivePredictor(AdaptiveSettings(experts=('velocity',)))
    assert adaptive.names == ('none', 'velocity')


def test_the_pattern_library_grown_incrementally_is_the_library_built_at_once() -> None:
    rng = np.random.default_rng(2)
    t = np.cumsum(rng.uniform(0.15, 0.25, 700))
    x = breathing(t) + rng.normal(0.0, 1e-4, (t.size, 3))
    settings = PatternSettings(train_s=40.0)  # the library wraps several times
    p = PatternPredictor(settings)
    for ti, xi in zip(t, x):
        p.update(float(ti), xi)
    assert p._patterns is not None and p._futures is not None
    ht, hx = p._history.arrays()
    anchors = p._lib_anchor[p._head:p._tail]
    assert anchors[0] >= ht[-1] - 40.0 - 1.0 - 1e-9
    assert np.allclose(np.diff(anchors), settings.anchor_step_s)
    feats, targets = p._examples(ht, hx, anchors)
    assert np.allclose(p._patterns, feats.reshape(len(anchors), -1), atol=1e-15)
    assert np.allclose(p._futures, targets, atol=1e-15)
    assert p._norms is not None and p._bound is not None
    assert np.allclose(p._norms, (p._patterns ** 2).sum(axis=1), rtol=1e-12, atol=0.0)
    coords = p._patterns @ p._basis
    assert np.allclose(p._bound[:-1].T, coords, rtol=1e-12, atol=1e-18)
    assert np.allclose(p._bound[-1], -0.5 * (coords ** 2).sum(axis=1), rtol=1e-12, atol=0.0)


def simulate(t1: float, t2: float, delay_s: float, r: np.ndarray, dt: float) -> np.ndarray:
    """T1·ẏ + y = T2·ṙ + r, with r delayed by delay_s (fine Euler steps)."""
    shift = int(round(delay_s / dt))
    rd = np.concatenate([np.full(shift, r[0]), r[:r.size - shift]])
    y = np.empty_like(rd)
    w = rd[0] * (1 - t2 / t1)
    for i, ri in enumerate(rd):
        y[i] = w + (t2 / t1) * ri
        w += dt / t1 * ((1 - t2 / t1) * ri - w)
    return y


def test_the_response_is_identified_from_commanded_and_measured_motion() -> None:
    dt = 0.01
    t = np.arange(0.0, 40.0, dt)
    r = 0.005 * (np.sin(2 * math.pi * 0.25 * t) + 0.4 * np.sin(2 * math.pi * 0.61 * t + 1.0))
    y = simulate(0.26, 0.12, 0.05, r, dt)
    inverse = ResponseInverse(0.5, 0.0)
    for ti, ri, yi in zip(t, r, y):
        inverse.observe(float(ti), np.array([0.0, ri, 0.0]), np.array([0.0, yi, 0.0]))
    assert inverse.fits > 0
    assert inverse.t1_s[1] == pytest.approx(0.26, abs=0.03)
    assert inverse.t2_s[1] == pytest.approx(0.12, abs=0.04)
    # Axes that did not move keep their initial model.
    assert inverse.t1_s[0] == 0.5 and inverse.t2_s[0] == 0.0


def test_the_inverse_makes_the_modelled_couch_follow_the_desired_motion() -> None:
    dt = 0.01
    t = np.arange(0.0, 30.0, dt)
    d = 0.005 * np.sin(2 * math.pi * 0.3 * t)
    rate = 0.005 * 2 * math.pi * 0.3 * np.cos(2 * math.pi * 0.3 * t)
    inverse = ResponseInverse(0.29, 0.15, identify=False)
    r = np.array([inverse.reference(float(ti), np.array([0, di, 0]), np.array([0, vi, 0]))[1]
                  for ti, di, vi in zip(t, d, rate)])
    compensated = simulate(0.29, 0.15, 0.0, r, dt)
    plain = simulate(0.29, 0.15, 0.0, d, dt)
    late = t > 5.0
    assert np.abs(compensated - d)[late].max() < 0.1 * np.abs(plain - d)[late].max()


@pytest.mark.parametrize(('t1', 't2'), [(0.1, 0.2), (-0.1, 0.0), (float('nan'), 0.0), (2.0, 0.0)])
def test_invalid_response_models_are_refused(t1: float, t2: float) -> None:
    with pytest.raises(SettingsError):
        ResponseInverse(t1, t2)


def test_make_tracking_builds_the_loop_with_and_without_prediction() -> None:
    on = make_tracking(TrackingOptions(directions=('lateral', 'longitudinal', 'vertical')))
    assert isinstance(on.predictor, AdaptivePredictor)
    assert on.compensation is not None and on.lag is not None
    assert on.lag_s == pytest.approx(0.02)
    off = make_tracking(TrackingOptions(predict=False))
    assert isinstance(off.predictor, HoldPredictor)
    assert off.compensation is None and off.lag is None
    assert off.lag_s == pytest.approx(0.2)
    with pytest.raises(SettingsError):
        make_tracking(TrackingOptions(predictor='crystal_ball'))
    # The largest lag estimate (0.6 s unless told), at least the initial one.
    assert on.lag is not None and on.lag.max_lag_s == pytest.approx(0.6)
    bounded = make_tracking(TrackingOptions(max_lag_s=0.15))
    assert bounded.lag is not None and bounded.lag.max_lag_s == pytest.approx(0.15)
    for bad in ({'max_lag_s': 0.0}, {'max_lag_s': math.nan}, {'max_lag_s': 0.1, 'lag_s': 0.3},
                {'guard_memory_s': -1.0}, {'guard_memory_s': math.nan},
                {'guard_memory_s': math.inf}, {'guard_warmup_s': -1.0}):
        with pytest.raises(SettingsError):
            make_tracking(TrackingOptions(**bad))
    # The loop guard: on with prediction (30 s memory, 40 s warm-up), off without or at 0.
    assert on.guard is not None and (on.guard.memory_s, on.guard.warmup_s) == (30.0, 40.0)
    assert off.guard is None
    assert make_tracking(TrackingOptions(guard_memory_s=0.0)).guard is None


def test_a_couch_far_behind_does_not_push_the_lag_estimate_past_its_bound() -> None:
    """A couch that falls 0.5 s behind (at its limits) is estimated at the bound."""
    from couch_controller.tracking import LagEstimator
    lag = LagEstimator(0.02, max_lag_s=0.15)
    t = np.arange(0.0, 30.0, 0.01)
    for ti in t:
        ref = np.array([0.0, 0.005 * math.sin(2 * math.pi * 0.3 * ti), 0.0])
        late = np.array([0.0, 0.005 * math.sin(2 * math.pi * 0.3 * (ti - 0.5)), 0.0])
        lag.observe(float(ti), ref, late)
    assert lag.updates > 0 and lag.estimate_s == pytest.approx(0.15)


def test_a_target_that_does_not_move_gives_a_finite_forecast() -> None:
    """Every expert forecasts a still target exactly: their errors are all zero, and the
    weights must not become 0/0 (a NaN reference, refused by the node, stopped tracking)."""
    adaptive = AdaptivePredictor()
    still = np.array([0.001, -0.002, 0.0005])
    for ti in np.arange(0.0, 30.0, 0.2):
        adaptive.update(float(ti), still)
        adaptive.predict(ti + 0.3)
    assert np.all(np.isfinite(adaptive.weights))
    assert np.allclose(adaptive.predict(30.5), still, atol=1e-12)
    controller = make_tracking(TrackingOptions(directions=('lateral', 'longitudinal', 'vertical')))
    for ti in np.arange(0.0, 30.0, 0.2):
        controller.measurement(float(ti), still)
        for k in range(20):
            now = ti + 0.01 * k
            reference = controller.reference(now)
            assert np.all(np.isfinite(reference))
            controller.observe(now, reference, reference)


def test_the_bounded_neighbour_search_finds_the_same_neighbours_as_a_full_search() -> None:
    rng = np.random.default_rng(5)
    t = np.cumsum(rng.uniform(0.15, 0.25, 900))
    x = breathing(t) * (1.0 + 0.3 * np.sin(0.05 * t))[:, None] + rng.normal(0.0, 2e-4, (t.size, 3))
    p = PatternPredictor(PatternSettings(train_s=120.0))
    bounded = 0
    for ti, xi in zip(t, x):
        p.update(float(ti), xi)
        p.maintain()
        if p._patterns is None:
            continue
        feats, _ = p._newest_features()
        query = feats.reshape(-1)
        distance = ((p._patterns - query) ** 2).sum(axis=1)
        k = min(p.settings.neighbours, distance.size)
        chosen, offsets, chosen_distance = p._nearest(query, k)
        full = np.argpartition(distance, k - 1)[:k]
        assert np.allclose(sorted(distance[chosen]), sorted(distance[full]), rtol=1e-12, atol=0.0)
        assert np.allclose(offsets, p._patterns[chosen] - query)
        assert np.allclose(chosen_distance, distance[chosen], rtol=1e-12, atol=0.0)
        bounded += p.searched < distance.size
        p.predict(float(ti) + 0.2)  # sets the k-th distance the next query starts from
    assert bounded > 500  # the bound did the work most of the time


def test_the_projection_basis_is_orthonormal_and_bounds_every_distance() -> None:
    from couch_controller.prediction import projection_basis
    basis = projection_basis(9)
    assert basis.shape == (27, 6)
    assert np.allclose(basis.T @ basis, np.eye(6), atol=1e-12)
    rng = np.random.default_rng(8)
    a, b = rng.normal(size=(200, 27)), rng.normal(size=(200, 27))
    assert np.all((((a - b) @ basis) ** 2).sum(axis=1) <= ((a - b) ** 2).sum(axis=1) + 1e-12)


def test_the_response_fit_filters_the_candidates_as_the_recursion_does() -> None:
    """The FFT filtering of every candidate lag at once equals the first-order recursion
    it stands for, started at the measured value and with r held over each step."""
    from couch_controller import tracking
    rng = np.random.default_rng(3)
    n = 257
    r = np.cumsum(rng.normal(0.0, 1e-4, n))
    inverse = ResponseInverse()
    spectra, powers = inverse._lags(n)
    filtered = np.fft.irfft(spectra * np.fft.rfft(r, n=2 * n)[None, :], n=2 * n, axis=1)[:, :n]
    y0 = 0.003
    for c, t1 in enumerate(tracking._T1_CANDIDATES_S):
        a = math.exp(-tracking._FIT_STEP_S / t1)
        out, state = np.empty(n), y0
        for i in range(n):
            state = a * state + (1.0 - a) * r[i]
            out[i] = state
        assert np.allclose(filtered[c] + powers[c] * y0, out, rtol=0.0, atol=1e-15)


def test_a_refit_is_spread_over_observations_in_stages_one_axis_at_a_time() -> None:
    dt = 0.01
    t = np.arange(0.0, 12.0, dt)
    r = 0.005 * np.sin(2 * math.pi * 0.25 * t)
    y = simulate(0.26, 0.12, 0.0, r, dt)
    inverse = ResponseInverse(0.5, 0.0)
    models = []
    for ti, ri, yi in zip(t, r, y):
        inverse.observe(float(ti), np.array([ri, ri, ri]), np.array([yi, yi, yi]))
        models.append((inverse.fits, inverse.t1_s.copy()))
    changed = [next(i for i, (_, t1) in enumerate(models) if t1[k] != 0.5) for k in range(3)]
    done = next(i for i, (fits, _) in enumerate(models) if fits == 1)
    # Per axis five stages (the resampling, the filtering, three delays), the model set at
    # the last; the axes one after another, and the refit counted one observation later.
    assert changed[1] - changed[0] == 5 and changed[2] - changed[1] == 5
    assert list(models[changed[0]][1] != 0.5) == [True, False, False]
    assert done == changed[2] + 1
    assert models[changed[2]][0] == 0


def test_a_refit_waits_for_observations_with_time_to_spare() -> None:
    """A tick that brought a measurement records its observation but runs no stage."""
    dt = 0.01
    t = np.arange(0.0, 12.0, dt)
    r = 0.005 * np.sin(2 * math.pi * 0.25 * t)
    y = simulate(0.26, 0.12, 0.0, r, dt)
    busy, spare = ResponseInverse(0.5, 0.0), ResponseInverse(0.5, 0.0)
    for i, (ti, ri, yi) in enumerate(zip(t, r, y)):
        busy.observe(float(ti), np.array([ri] * 3), np.array([yi] * 3), spare=i % 2 == 0)
        spare.observe(float(ti), np.array([ri] * 3), np.array([yi] * 3))
    assert busy.fits >= 1 and busy._samples.newest_t == spare._samples.newest_t
    assert np.allclose(busy.t1_s, spare.t1_s, atol=0.03)


@pytest.mark.parametrize('bad', [0.0, -0.1, math.nan, math.inf, 1e9, 'far'])
def test_the_node_refuses_a_largest_lag_it_cannot_use(bad: object) -> None:
    """max_lag_s, as the controller node declares it: zero, negative, NaN, infinite, huge
    or not a number is refused before any tracking starts."""
    from couch_controller.controller_node import PARAMETERS
    from couch_interfaces.params import check_value

    spec = next(s for s in PARAMETERS if s.name == 'max_lag_s')
    assert check_value(spec, 0.3) == 0.3
    with pytest.raises((TypeError, ValueError)):
        check_value(spec, bad)
