"""The controller's tracking core and predictors on real respiratory traces and on the
simulated couch: the offline evaluator, a predictor comparison on a liver trace, and the
tumour gate over every shared trace. Here, not in couch_controller, because the trace
formats and the plant are the simulated room's."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from couch_controller.prediction import make_predictor
from couch_controller.tumour_input import TumourGate
from couch_sim.bags.traces import Trace, load_trace
from couch_sim.errors import EvaluationError
from couch_sim.evaluation.evaluate import evaluate, rms_3d_mm

DATA = Path(__file__).resolve().parents[2] / 'data' / 'traces'
KIM = DATA / 'kim'


def test_evaluator_on_a_sine_tracks_and_is_deterministic() -> None:
    t = np.arange(0.0, 40.0, 0.2)
    pos = np.column_stack([np.zeros_like(t), 0.005 * np.sin(2 * np.pi * 0.2 * t),
                           0.002 * np.sin(2 * np.pi * 0.2 * t)])
    trace = Trace('sine', t, pos)
    a = evaluate(trace, predictor='ridge', compensate=False)
    b = evaluate(trace, predictor='ridge', compensate=False)
    assert a.e_rms_tracking_mm == b.e_rms_tracking_mm  # bit-identical
    assert a.e_rms_static_mm == pytest.approx(rms_3d_mm(pos))
    assert a.reduction > 0.7
    assert 0.05 < a.lag_estimate_s < 0.4  # the couch's own lag
    # With the couch's response inverted, what lag is left is the transport delay.
    c = evaluate(trace, predictor='ridge')
    assert c.compensate and c.reduction > 0.7
    assert 0.0 <= c.lag_estimate_s < 0.1


def test_evaluator_refuses_bad_settings() -> None:
    trace = Trace('t', np.array([0.0, 1.0]), np.zeros((2, 3)))
    with pytest.raises(EvaluationError, match='latency'):
        evaluate(trace, latency_s=-0.1)
    with pytest.raises(EvaluationError, match='imaging rate'):
        evaluate(trace, imaging_rate_hz=0.0)


def test_prediction_recovers_what_latency_loses_on_a_liver_trace() -> None:
    trace = load_trace(KIM / 'LiverTraj_LargeSI70s_robot.txt', 'kim').head(70.0)
    three = ('lateral', 'longitudinal', 'vertical')
    held = evaluate(trace, latency_s=0.2, predict=False, directions=three)
    predicted = evaluate(trace, latency_s=0.2, predictor='pattern', directions=three)
    assert held.reduction < predicted.reduction
    assert predicted.reduction > 0.6
    summary = predicted.summary()
    assert set(summary) >= {'e_rms_static_mm', 'e_rms_tracking_mm', 'reduction', 'latency_s',
                            'predict'}


def test_on_a_real_liver_trace_pattern_beats_ridge_beats_none() -> None:
    trace = load_trace(KIM / 'LiverTraj_RegularBreathing70s_robot.txt', 'kim').head(120.0)
    horizon = 0.35
    scores = {}
    for kind in ('none', 'ridge', 'pattern'):
        p = make_predictor(kind)
        errors = []
        for t, x in zip(trace.t_s, trace.position_m):
            p.update(float(t), x)
            if 30.0 < t < trace.t_s[-1] - horizon:
                errors.append(p.predict(t + horizon) - trace.position_at(t + horizon))
        scores[kind] = float(np.sqrt((np.array(errors) ** 2).sum(axis=1).mean()))
    assert scores['pattern'] < scores['ridge'] < 0.8 * scores['none']


def test_every_shared_trace_passes_the_gate() -> None:
    """The defaults refuse nothing of real breathing: every sample of the shipped KIM and
    external-marker traces is accepted (received 50 ms after it was true)."""
    files = [(p, 'kim') for p in sorted((DATA / 'kim').rglob('*.txt'))] + \
        [(p, 'extmarker') for p in sorted((DATA / 'extmarker').glob('*.csv'))]
    assert len(files) > 20
    for path, fmt in files:
        trace = load_trace(path, fmt)
        gate = TumourGate()
        refusals = [r for t, p in zip(trace.t_s, trace.position_m)
                    if (r := gate.check(float(t), p, now_s=float(t) + 0.05)) is not None]
        assert refusals == [], (path.name, refusals[:3])
