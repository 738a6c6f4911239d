"""Offline tracking evaluation: a trace, the tracking controller and the plant, without ROS.

The loop, faster than real time:

- the plant (``couch_sim``'s core, hexapod by default) steps at 1 ms;
- the imaging system delivers each trace sample ``latency_s`` after the time it was true
  (its stamp is the time it was true); with ``imaging_rate_hz`` it samples the trace
  (linearly interpolated) at that rate instead, so that a rate as high as the control
  rate stands for the paper's setting, a tumour position known at once;
- every ``control_period_s`` the tracking controller feeds the samples that have arrived
  to its predictor, observes the measured table-top pose and commands a new pose reference;
- the tracking error at each trace sample time is the tumour displacement plus the couch's
  displacement from the baseline (the couch pose interpolated between control ticks).

e_RMS is the RMS over the trace of the 3D distance between tumour and beam; static means no
tracking (the tumour displacement itself).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from couch_controller.prediction import HoldPredictor, Predictor, make_predictor, predictor_name
from couch_controller.tracking import DEFAULT_DIRECTIONS, LEAD_FRACTION, TrackingController
from couch_sim.bags.traces import Trace, rms_3d_mm
from couch_sim.errors import EvaluationError
from couch_sim.plant.core import CommandError, Plant, PlantParameters, default_parameters

#: How often the tracking controller commands a new reference in the evaluation, s.
CONTROL_PERIOD_S = 0.01
#: The initial couch lag the forecast covers (the hexapod's measured response lag is
#: about 0.2 s at breathing frequencies; the online estimate takes over after a few s).
INITIAL_LAG_S = 0.2


@dataclass
class TrackingResult:
    """What ``evaluate`` measured; ``summary()`` is couch_track's JSON."""

    trace: str
    latency_s: float
    predict: bool
    predictor: str
    directions: tuple[str, ...]
    e_rms_static_mm: float
    e_rms_tracking_mm: float
    lag_estimate_s: float
    real_time_factor: float
    imaging_rate_hz: float | None
    t_s: np.ndarray = field(repr=False)
    tumour_m: np.ndarray = field(repr=False)
    error_m: np.ndarray = field(repr=False)
    couch_m: np.ndarray = field(repr=False)

    @property
    def reduction(self) -> float:
        """1 − e_RMS(tracking) / e_RMS(static)."""
        if self.e_rms_static_mm <= 0.0:
            return 0.0
        return 1.0 - self.e_rms_tracking_mm / self.e_rms_static_mm

    def summary(self) -> dict[str, Any]:
        return {
            'trace': self.trace,
            'e_rms_static_mm': self.e_rms_static_mm,
            'e_rms_tracking_mm': self.e_rms_tracking_mm,
            'reduction': self.reduction,
            'latency_s': self.latency_s,
            'predict': self.predict,
            'predictor': self.predictor,
            'directions': list(self.directions),
            'lag_estimate_s': self.lag_estimate_s,
            'imaging_rate_hz': self.imaging_rate_hz,
            'duration_s': float(self.t_s[-1] - self.t_s[0]),
            'real_time_factor': self.real_time_factor,
        }


def evaluate(trace: Trace, params: PlantParameters | None = None, latency_s: float = 0.0,
             predict: bool = True, directions: tuple[str, ...] = DEFAULT_DIRECTIONS,
             predictor: str = 'ridge', control_period_s: float = CONTROL_PERIOD_S,
             initial_lag_s: float = INITIAL_LAG_S,
             imaging_rate_hz: float | None = None,
             predictor_options: dict[str, Any] | None = None,
             lead_fraction: float = LEAD_FRACTION,
             model: Predictor | None = None) -> TrackingResult:
    """Close the loop between ``trace``, the tracking controller and a plant.

    ``predictor_options`` set the predictor's settings by name; ``model``, when given, is
    the predictor itself (for example an oracle that knows the trace) and ``predictor``
    only names it in the result.
    """
    if not (math.isfinite(latency_s) and latency_s >= 0.0):
        raise EvaluationError(f'latency must be a finite number of seconds >= 0, got {latency_s!r}')
    if imaging_rate_hz is not None:
        if not (math.isfinite(imaging_rate_hz) and imaging_rate_hz > 0.0):
            raise EvaluationError(f'imaging rate must be > 0 Hz, got {imaging_rate_hz!r}')
        times = np.arange(trace.t_s[0], trace.t_s[-1] + 1e-12, 1.0 / imaging_rate_hz)
        imaged = Trace(trace.name, times, trace.position_at(times))
    else:
        imaged = trace
    params = params or default_parameters('hexapod')
    plant = Plant(params)
    forecaster = model
    if forecaster is None:
        forecaster = (make_predictor(predictor, **(predictor_options or {})) if predict
                      else HoldPredictor())
    controller = TrackingController(forecaster, directions, lag_s=initial_lag_s, estimate_lag=predict,
                                    lead_fraction=lead_fraction)
    steps_per_tick = max(int(round(control_period_s / params.step_s)), 1)
    tick_s = steps_per_tick * params.step_s
    t0 = float(trace.t_s[0])
    arrival = imaged.t_s - t0 + latency_s
    end_s = float(trace.t_s[-1] - t0)
    ticks = int(math.ceil(end_s / tick_s)) + 1
    couch_t = np.empty(ticks)
    couch_m = np.empty((ticks, 3))
    home = np.eye(4)
    nxt = 0
    started = time.perf_counter()
    for k in range(ticks):
        now = plant.time_s
        while nxt < arrival.size and arrival[nxt] <= now + 1e-12:
            controller.measurement(float(imaged.t_s[nxt] - t0), imaged.position_m[nxt])
            nxt += 1
        measured = home.copy()
        measured[:3, 3] = plant.platform_poses()[0, :3, 3]
        couch_t[k], couch_m[k] = now, measured[:3, 3]
        if controller.last_measurement_s is not None:
            reference = controller.reference(now)
            controller.observe(now, reference, measured)
            try:
                plant.set_pose_reference(reference)
            except CommandError:
                pass  # out of reach: the reference holds, as on the real couch
        plant.run(steps_per_tick)
    wall = time.perf_counter() - started
    times = trace.t_s - t0
    couch_at = np.column_stack([np.interp(times, couch_t, couch_m[:, k]) for k in range(3)])
    error = trace.position_m + couch_at
    return TrackingResult(
        trace=trace.name, latency_s=latency_s, predict=predict,
        predictor=(predictor if model is not None else predictor_name(predictor))
        if predict else 'none',
        directions=tuple(directions),
        e_rms_static_mm=rms_3d_mm(trace.position_m), e_rms_tracking_mm=rms_3d_mm(error),
        lag_estimate_s=controller.lag_s, real_time_factor=end_s / max(wall, 1e-9),
        imaging_rate_hz=imaging_rate_hz,
        t_s=times, tumour_m=trace.position_m, error_m=error, couch_m=couch_at)
