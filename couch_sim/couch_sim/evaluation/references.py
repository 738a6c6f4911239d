"""What a tracking result is measured against on the same couch: an oracle and an ideal couch.

- :class:`OraclePredictor` knows the future: it returns the true trace position at whatever
  time it is asked for. Passed as ``TrackingSetting.model`` (with ``lead_fraction`` 1.0),
  it runs the same loop as every other setting (controller, lag estimate, simulated couch),
  so that what remains of its error is the couch's, not the forecast's.
- :func:`ideal_couch` is a couch with nothing but its speed and acceleration limits and no
  lag, following the true current tumour position (negated) in the tracked directions at
  1 ms: the trajectory generator of the simulated couch, per Cartesian axis, with the model's
  joint limits. What it misses is what those limits alone forbid (and the untracked
  directions).

A setting's reduction as a fraction of either says how much of what is reachable it
reaches. Pure numpy and the compiled trajectory generator; no ROS, no clock.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from couch_controller.tracking import direction_axes
from couch_sim.bags.traces import Trace, rms_3d_mm
from couch_sim.errors import EvaluationError
from couch_sim.plant.parameters import PlantParameters
from couch_sim.plant.trajectory import TrajectoryGenerator

#: The forecast lead of the oracle: exactly the estimated couch lag (a real forecast leads
#: by less because it errs more the farther it looks; the oracle does not err).
ORACLE_LEAD_FRACTION = 1.0
#: The ideal couch's step, s (the simulated couch's).
IDEAL_STEP_S = 1e-3


class OraclePredictor:
    """A predictor that returns the true position of ``trace`` at the time asked.

    The tracking loop's times start at the trace's first sample (``evaluate_many``), so
    ``t_s`` is taken from there. Measurements are accepted and ignored (but for their time).
    """

    def __init__(self, trace: Trace) -> None:
        self._t0 = float(trace.t_s[0])
        self._t = trace.t_s
        self._x = [np.ascontiguousarray(trace.position_m[:, k]) for k in range(3)]
        self._last: float | None = None

    def update(self, t_s: float, position_m: np.ndarray) -> None:
        self._last = float(t_s)

    def predict(self, t_s: float) -> np.ndarray:
        t = t_s + self._t0
        return np.array([float(np.interp(t, self._t, x)) for x in self._x])

    def trajectory(self, horizons_s: np.ndarray) -> np.ndarray:
        """The true positions (3, m) at the newest measurement's time plus each horizon."""
        t = (self._last or 0.0) + self._t0 + np.asarray(horizons_s, dtype=float)
        out: np.ndarray = np.stack([np.interp(t, self._t, x) for x in self._x])
        return out

    def maintain(self) -> bool:
        return False

    @property
    def last_time_s(self) -> float | None:
        return self._last


def cartesian_limits(params: PlantParameters) -> tuple[np.ndarray, np.ndarray]:
    """Speed (m/s) and acceleration (m/s²) limits (3,) per Cartesian axis of the ideal couch.

    The hexapod's: its base-leg joints' limits (all six alike; Jöhl et al.'s 20.09 mm/s and
    72.93 mm/s²), the smallest if they differ. The serial models' first three joints are
    the Cartesian translations, and their limits are used as they are.
    """
    speed, accel = np.asarray(params.speed_limit, float), np.asarray(params.accel_limit, float)
    if params.model == 'hexapod':
        return np.full(3, speed.min()), np.full(3, accel.min())
    return speed[:3].copy(), accel[:3].copy()


@dataclass(frozen=True)
class IdealCouchResult:
    """The ideal couch on one trace: e_RMS without and with it, and its motion."""

    trace: str
    directions: tuple[str, ...]
    e_rms_static_mm: float
    e_rms_tracking_mm: float
    t_s: np.ndarray = field(repr=False)
    couch_m: np.ndarray = field(repr=False)

    @property
    def reduction(self) -> float:
        """1 − e_RMS(tracking) / e_RMS(static), as ``TrackingResult.reduction``."""
        if self.e_rms_static_mm <= 0.0:
            return 0.0
        return 1.0 - self.e_rms_tracking_mm / self.e_rms_static_mm


def ideal_couch(trace: Trace, directions: Sequence[str], speed_limit_m_s: np.ndarray,
                accel_limit_m_s2: np.ndarray, step_s: float = IDEAL_STEP_S) -> IdealCouchResult:
    """Follow minus the true tumour position with only the speed and acceleration limits.

    The couch starts at rest at the baseline, as the simulated one does; at each step of
    ``step_s`` its reference is the trace (linearly interpolated) negated in ``directions``
    and zero in the others, and its position is the trajectory generator's output of that
    same step (no lag). The error at each trace sample is scored as ``evaluate`` scores it.

    Args:
        trace: the tumour displacement.
        directions: the tracked directions (``couch_controller.tracking.AXES``).
        speed_limit_m_s: (3,) per Cartesian axis, m/s.
        accel_limit_m_s2: (3,) per Cartesian axis, m/s².
        step_s: the generator's step, s.

    Raises:
        EvaluationError: a step that is not a positive finite number.
        SettingsError: an unknown or repeated direction.
    """
    if not (math.isfinite(step_s) and step_s > 0.0):
        raise EvaluationError(f'ideal couch step must be > 0 s, got {step_s!r}')
    axes = direction_axes(directions)
    t0 = float(trace.t_s[0])
    times = trace.t_s - t0
    steps = int(math.ceil(times[-1] / step_s - 1e-9)) + 1
    grid = np.arange(steps) * step_s
    references = np.zeros((steps, 3))
    for axis in axes:
        references[:, axis] = -np.interp(grid, times, trace.position_m[:, axis])
    generator = TrajectoryGenerator(speed_limit_m_s, accel_limit_m_s2, step_s, (3,))
    couch_grid = generator.follow(references)
    couch = np.column_stack([np.interp(times, grid, couch_grid[:, k]) for k in range(3)])
    error = trace.position_m + couch
    return IdealCouchResult(trace=trace.name, directions=tuple(directions),
                            e_rms_static_mm=rms_3d_mm(trace.position_m),
                            e_rms_tracking_mm=rms_3d_mm(error), t_s=times, couch_m=couch)
