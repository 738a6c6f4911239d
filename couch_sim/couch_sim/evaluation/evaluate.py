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
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from couch_controller.prediction import Predictor, predictor_name
from couch_controller.tracking import TrackingController, TrackingOptions, make_tracking
from couch_kinematics.errors import KinematicsError
from couch_sim.bags.traces import Trace, rms_3d_mm
from couch_sim.errors import EvaluationError
from couch_sim.plant.core import CommandError, Plant, PlantParameters, default_parameters

#: How often the tracking controller commands a new reference in the evaluation, s.
CONTROL_PERIOD_S = 0.01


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
    compensate: bool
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
            'compensate': self.compensate,
            'duration_s': float(self.t_s[-1] - self.t_s[0]),
            'real_time_factor': self.real_time_factor,
        }


@dataclass(frozen=True)
class TrackingSetting(TrackingOptions):
    """One setting of the tracking loop: what ``evaluate`` and ``evaluate_many`` take.

    The tracking controller's options (the controller node's, by default) and the imaging
    system's: its latency and its rate (None: the trace's own samples). ``model``, when
    given, replaces the predictor by an instance (an oracle, say); ``predictor`` then only
    names it.
    """

    latency_s: float = 0.0
    imaging_rate_hz: float | None = None
    model: Predictor | None = None

    def check(self) -> None:
        """Raises EvaluationError for a setting the loop cannot run."""
        if not (math.isfinite(self.latency_s) and self.latency_s >= 0.0):
            raise EvaluationError(f'latency must be a finite number of seconds >= 0, '
                                  f'got {self.latency_s!r}')
        rate = self.imaging_rate_hz
        if rate is not None and not (math.isfinite(rate) and rate > 0.0):
            raise EvaluationError(f'imaging rate must be > 0 Hz, got {rate!r}')

    def controller(self) -> TrackingController:
        """A fresh tracking controller: the one the controller node would make."""
        return make_tracking(self, self.model)

    def predictor_label(self) -> str:
        if not self.predict:
            return 'none'
        return self.predictor if self.model is not None else predictor_name(self.predictor)


def evaluate(trace: Trace, params: PlantParameters | None = None,
             control_period_s: float = CONTROL_PERIOD_S, **setting: Any) -> TrackingResult:
    """Close the loop between ``trace``, the tracking controller and a plant.

    ``setting`` are the fields of :class:`TrackingSetting` (an unknown one raises
    EvaluationError).
    """
    if 'directions' in setting:
        setting['directions'] = tuple(setting['directions'])
    try:
        one = TrackingSetting(**setting)
    except TypeError as err:
        raise EvaluationError(f'tracking setting: {err}') from err
    return evaluate_many(trace, [one], params, control_period_s)[0]


class _Loop:
    """One setting's imaging stream and controller inside ``evaluate_many``."""

    def __init__(self, trace: Trace, setting: TrackingSetting, t0: float):
        self.setting = setting
        if setting.imaging_rate_hz is not None:
            times = np.arange(trace.t_s[0], trace.t_s[-1] + 1e-12, 1.0 / setting.imaging_rate_hz)
            self.imaged = Trace(trace.name, times, trace.position_at(times))
        else:
            self.imaged = trace
        self.stamps = self.imaged.t_s - t0
        self.arrival = self.stamps + setting.latency_s
        self.next = 0
        self.controller = setting.controller()

    def feed(self, now_s: float) -> None:
        """Give the controller every sample that has arrived by ``now_s``."""
        arrival, n = self.arrival, self.arrival.size
        while self.next < n and arrival[self.next] <= now_s + 1e-12:
            self.controller.measurement(float(self.stamps[self.next]),
                                        self.imaged.position_m[self.next])
            self.next += 1


def evaluate_many(trace: Trace, settings: Sequence[TrackingSetting],
                  params: PlantParameters | None = None,
                  control_period_s: float = CONTROL_PERIOD_S) -> list[TrackingResult]:
    """``evaluate`` for several settings on one trace at once, in one batch of plants.

    Each setting has its own imaging stream, controller and couch; the couches step
    together (one compiled batch), which is what makes a study of many settings cheap.
    The results are those ``evaluate`` gives for each setting alone.
    """
    if not settings:
        return []
    for setting in settings:
        setting.check()
    params = params or default_parameters('hexapod')
    plant = Plant(params, n=len(settings))
    t0 = float(trace.t_s[0])
    loops = [_Loop(trace, setting, t0) for setting in settings]
    steps_per_tick = max(int(round(control_period_s / params.step_s)), 1)
    tick_s = steps_per_tick * params.step_s
    end_s = float(trace.t_s[-1] - t0)
    ticks = int(math.ceil(end_s / tick_s)) + 1
    couch_t = np.empty(ticks)
    couch_m = np.empty((ticks, len(loops), 3))
    references = np.repeat(np.eye(4)[None], len(loops), axis=0)
    measured = np.repeat(np.eye(4)[None], len(loops), axis=0)
    started = time.perf_counter()
    for k in range(ticks):
        now = plant.time_s
        measured[:, :3, 3] = plant.platform_poses()[:, :3, 3]
        couch_t[k], couch_m[k] = now, measured[:, :3, 3]
        commanded = False
        for i, loop in enumerate(loops):
            loop.feed(now)
            controller = loop.controller
            if controller.last_measurement_s is None:
                continue
            reference = controller.reference(now)
            controller.observe(now, reference, measured[i])
            references[i] = reference
            commanded = True
        if commanded:
            _command(plant, references)
        plant.run(steps_per_tick)
    wall = time.perf_counter() - started
    times = trace.t_s - t0
    results = []
    for i, loop in enumerate(loops):
        couch_at = np.column_stack([np.interp(times, couch_t, couch_m[:, i, k]) for k in range(3)])
        error = trace.position_m + couch_at
        setting = loop.setting
        results.append(TrackingResult(
            trace=trace.name, latency_s=setting.latency_s, predict=setting.predict,
            predictor=setting.predictor_label(), directions=tuple(setting.directions),
            e_rms_static_mm=rms_3d_mm(trace.position_m), e_rms_tracking_mm=rms_3d_mm(error),
            lag_estimate_s=loop.controller.lag_s,
            real_time_factor=len(loops) * end_s / max(wall, 1e-9),
            imaging_rate_hz=setting.imaging_rate_hz, compensate=setting.compensating,
            t_s=times, tumour_m=trace.position_m, error_m=error, couch_m=couch_at))
    return results


def _command(plant: Plant, references: np.ndarray) -> None:
    """Command every couch its reference; a couch whose pose is out of reach keeps its last
    reference, as on the real couch (the batch is refused as a whole, so it is retried
    without the refused ones)."""
    try:
        plant.set_pose_reference(references)
        return
    except CommandError:
        pass
    held = plant.reference.copy()
    for i in range(plant.n):
        try:
            held[i] = plant.kinematics.inverse(references[i])
        except KinematicsError:
            pass  # out of reach: this couch's reference holds
    plant.set_joint_reference(held)
