"""Tracking controller and latency estimation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from couch_controller.prediction import HoldPredictor
from couch_controller.tracking import LagEstimator, TrackingController, direction_axes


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
