"""Tumour tracking: move the table top against the tumour's motion, ahead of the latency.

The tracking controller receives tumour displacements (from their planned position, in
``iec_fixed``, stamped with the time they were true) and, at its own control rate, returns
the table-top pose reference: the baseline pose (where the setup correction left the
couch) shifted by minus the tumour displacement in the tracked directions, forecast by a
predictor to about the time at which the couch will have got there (now plus
``lead_fraction`` of the couch's response lag). The lag is a parameter and is re-estimated
online from the measured couch pose against the reference (:class:`LagEstimator`). The
tracking error is the tumour position relative to the beam: its displacement plus the
couch's displacement from the baseline.

Pure numpy, no ROS; times are arguments.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Sequence

import numpy as np

from couch_controller.errors import SettingsError
from couch_controller.prediction import Predictor

#: Direction names and their iec_fixed axes.
AXES = {'lateral': 0, 'longitudinal': 1, 'vertical': 2}
#: How far ahead of the couch's lag the forecast is asked for. A forecast errs more the
#: farther it looks; leading by somewhat less than the lag trades a little lag for less
#: forecast error (on the liver traces at 0.2 s latency: 0.85 → +0.3 points of median
#: reduction against 1.0; 0.7 and 1.15 were worse).
LEAD_FRACTION = 0.85
#: The paper's tracked directions (Jöhl et al. tracked longitudinal and vertical motion).
DEFAULT_DIRECTIONS = ('longitudinal', 'vertical')


def direction_axes(directions: Iterable[str]) -> tuple[int, ...]:
    """Axes of the named directions; raises SettingsError for an unknown or repeated name."""
    names = list(directions)
    if not names:
        raise SettingsError('at least one tracking direction is needed')
    unknown = [d for d in names if d not in AXES]
    if unknown:
        raise SettingsError(f'unknown tracking direction(s) {unknown}; known: {", ".join(AXES)}')
    if len(set(names)) != len(names):
        raise SettingsError(f'repeated tracking direction in {names}')
    return tuple(sorted(AXES[d] for d in names))


class LagEstimator:
    """The couch's response lag: the shift that best aligns measured with reference motion.

    Keeps ``window_s`` of (time, reference translation, measured translation) and, every
    ``every_s``, finds the delay d in [0, ``max_lag_s``] minimizing the mean squared
    difference between measured(t) and reference(t − d) (grid of ``resolution_s``, then a
    parabola through the best three points). The estimate changes only while the reference
    moves more than ``min_motion_m`` (RMS); otherwise the last one holds.
    """

    def __init__(self, initial_s: float, window_s: float = 20.0, max_lag_s: float = 0.6,
                 resolution_s: float = 0.01, every_s: float = 2.0, min_motion_m: float = 5e-4):
        if not (math.isfinite(initial_s) and 0.0 <= initial_s <= max_lag_s):
            raise SettingsError(f'initial lag {initial_s!r} s outside [0, {max_lag_s}] s')
        self.estimate_s = float(initial_s)
        self.window_s, self.max_lag_s = window_s, max_lag_s
        self.resolution_s, self.every_s, self.min_motion_m = resolution_s, every_s, min_motion_m
        self._t: deque[float] = deque()
        self._ref: deque[np.ndarray] = deque()
        self._meas: deque[np.ndarray] = deque()
        self._last_fit = -math.inf
        self.updates = 0

    def observe(self, t_s: float, reference_m: np.ndarray, measured_m: np.ndarray) -> float:
        """Add one sample; returns the current estimate, s."""
        if self._t and t_s <= self._t[-1]:
            return self.estimate_s
        self._t.append(float(t_s))
        self._ref.append(np.asarray(reference_m, dtype=float).reshape(3))
        self._meas.append(np.asarray(measured_m, dtype=float).reshape(3))
        while self._t[-1] - self._t[0] > self.window_s:
            self._t.popleft()
            self._ref.popleft()
            self._meas.popleft()
        if t_s - self._last_fit >= self.every_s and self._t[-1] - self._t[0] > 2 * self.max_lag_s:
            self._last_fit = t_s
            self._fit()
        return self.estimate_s

    def _fit(self) -> None:
        t = np.fromiter(self._t, float, len(self._t))
        ref, meas = np.array(self._ref), np.array(self._meas)
        if float(np.sqrt(((ref - ref.mean(axis=0)) ** 2).sum(axis=1).mean())) < self.min_motion_m:
            return
        valid = t >= t[0] + self.max_lag_s
        lags = np.arange(0.0, self.max_lag_s + 1e-12, self.resolution_s)
        costs = np.empty(lags.size)
        for i, d in enumerate(lags):
            shifted = np.column_stack([np.interp(t[valid] - d, t, ref[:, k]) for k in range(3)])
            costs[i] = float(((meas[valid] - shifted) ** 2).sum(axis=1).mean())
        best = int(np.argmin(costs))
        estimate = lags[best]
        if 0 < best < lags.size - 1:
            c0, c1, c2 = costs[best - 1:best + 2]
            curvature = c0 - 2.0 * c1 + c2
            if curvature > 0.0:
                estimate += 0.5 * self.resolution_s * (c0 - c2) / curvature
        self.estimate_s = float(min(max(estimate, 0.0), self.max_lag_s))
        self.updates += 1


class TrackingController:
    """Table-top pose references against the tumour motion, in the selected directions."""

    def __init__(self, predictor: Predictor, directions: Sequence[str] = DEFAULT_DIRECTIONS,
                 lag_s: float = 0.2, estimate_lag: bool = True, baseline: np.ndarray | None = None,
                 stale_after_s: float = 1.0, lead_fraction: float = LEAD_FRACTION):
        if not (math.isfinite(lead_fraction) and 0.0 <= lead_fraction <= 1.5):
            raise SettingsError(f'lead fraction {lead_fraction!r} outside [0, 1.5]')
        self.lead_fraction = float(lead_fraction)
        self.predictor = predictor
        self.axes = direction_axes(directions)
        self.directions = tuple(directions)
        self.lag = LagEstimator(lag_s) if estimate_lag else None
        self.fixed_lag_s = float(lag_s)
        self.baseline = np.eye(4) if baseline is None else np.array(baseline, dtype=float)
        self.stale_after_s = stale_after_s
        self.last_measurement_s: float | None = None
        self.last_position_m = np.zeros(3)

    @property
    def lag_s(self) -> float:
        """The response lag the forecast covers, s."""
        return self.lag.estimate_s if self.lag is not None else self.fixed_lag_s

    def set_baseline(self, table_top2room: np.ndarray) -> None:
        """The pose the tracking moves about (where the setup correction left the couch)."""
        self.baseline = np.array(table_top2room, dtype=float)

    def measurement(self, t_s: float, position_m: np.ndarray) -> None:
        """A tumour displacement true at ``t_s`` (its stamp)."""
        self.predictor.update(t_s, position_m)
        self.last_measurement_s = float(t_s)
        self.last_position_m = np.asarray(position_m, dtype=float).reshape(3).copy()

    def is_stale(self, now_s: float) -> bool:
        """True when no measurement is younger than ``stale_after_s``."""
        return self.last_measurement_s is None or now_s - self.last_measurement_s > self.stale_after_s

    def offset_m(self, now_s: float) -> np.ndarray:
        """The table-top translation from the baseline to command at ``now_s`` (3,)."""
        forecast = self.predictor.predict(now_s + self.lead_fraction * self.lag_s)
        offset = np.zeros(3)
        for axis in self.axes:
            offset[axis] = -forecast[axis]
        return offset

    def reference(self, now_s: float) -> np.ndarray:
        """The table-top pose reference (4, 4) at ``now_s``."""
        pose = self.baseline.copy()
        pose[:3, 3] += self.offset_m(now_s)
        return pose

    def observe(self, now_s: float, reference: np.ndarray, measured: np.ndarray) -> None:
        """Feed the lag estimator with the commanded and the measured pose (4, 4) at now_s."""
        if self.lag is not None:
            self.lag.observe(now_s, reference[:3, 3] - self.baseline[:3, 3],
                             measured[:3, 3] - self.baseline[:3, 3])

    def tracking_error_m(self, tumour_m: np.ndarray, measured: np.ndarray) -> np.ndarray:
        """The tumour relative to the beam (3,): its displacement plus the couch's."""
        reference: np.ndarray = np.asarray(tumour_m, dtype=float) + (measured[:3, 3] - self.baseline[:3, 3])
        return reference
