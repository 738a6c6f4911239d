"""Forecasting the tumour position over the system latency, from irregularly timed samples.

A tracking couch always acts late: the imaging system reports a position some time after it
was true, and the couch answers its reference with its own lag. A predictor takes the
measurement history and returns where the tumour will be at a later time.

- :class:`HoldPredictor` (``none``): no prediction, the last measured position.
- :class:`VelocityPredictor`: a local straight-line fit over the last ``window_s``,
  extrapolated (the simplest model-based alternative).
- :class:`RidgePredictor`: linear (ridge) regression on recent samples, the family that did
  best in published comparisons of respiratory prediction filters (Sharp et al. 2004;
  Krauss et al. 2011; Pohl et al. 2022). The history is resampled on a uniform grid
  (linear interpolation, which is what makes irregular imaging times of 5–30 Hz usable);
  the features are the displacements of the last ``taps`` grid points relative to the
  newest one, the targets the displacements at several horizons ahead (0 to
  ``max_horizon_s``); the weights are refit every ``refit_s`` on the last ``train_s`` of
  history by ridge regression (one solve shared by all horizons and axes), and a forecast
  at any horizon interpolates between the trained ones. Until enough history has been
  seen it falls back to the velocity predictor.

The README's tracking section compares them on the liver traces. Pure numpy, no ROS; times
are arguments.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from couch_controller.errors import MeasurementError, SettingsError
from couch_controller.window import SampleWindow


class Predictor(Protocol):
    """What the tracking controller needs of a predictor."""

    def update(self, t_s: float, position_m: np.ndarray) -> None:
        """Add a measurement taken at ``t_s`` (times increase)."""

    def predict(self, t_s: float) -> np.ndarray:
        """The forecast position (3,) at ``t_s`` (at or after the last measurement)."""

    def trajectory(self, horizons_s: np.ndarray) -> np.ndarray:
        """Forecasts (3, m) at the newest measurement's time plus each of ``horizons_s``."""

    def maintain(self) -> bool:
        """Do work an update left due (a refit); True if there was some.

        The tracking loop calls it on a control tick that brought no measurement, so that
        a refit does not lengthen the tick that did (a 5 Hz imager leaves 19 ticks of 20
        free). Work nobody did is done by the next update, first: a caller that never
        calls this gets each refit one measurement later.
        """

    @property
    def last_time_s(self) -> float | None:
        """Time of the newest measurement, None before the first."""


def resampling_matrix(source_s: np.ndarray, target_s: np.ndarray) -> np.ndarray:
    """M (len(source_s), len(target_s)) such that ``values @ M`` interpolates rows of
    values given at ``source_s`` (increasing) linearly at ``target_s``, holding the end
    values beyond the ends (as ``np.interp``): one product instead of an interp per row."""
    source = np.asarray(source_s, dtype=float)
    target = np.clip(np.asarray(target_s, dtype=float), source[0], source[-1])
    i = np.clip(np.searchsorted(source, target, side='right') - 1, 0, source.size - 2)
    f = (target - source[i]) / (source[i + 1] - source[i])
    matrix = np.zeros((source.size, target.size))
    columns = np.arange(target.size)
    np.add.at(matrix, (i, columns), 1.0 - f)
    np.add.at(matrix, (i + 1, columns), f)
    return matrix


class _History:
    """Measurements kept for ``keep_s`` seconds behind the newest one (at least two)."""

    def __init__(self, keep_s: float):
        self.keep_s = keep_s
        self._window = SampleWindow(keep_s, 3, min_count=2)

    def add(self, t_s: float, position_m: np.ndarray) -> None:
        p = np.asarray(position_m, dtype=float).reshape(3)
        if not (math.isfinite(t_s) and np.all(np.isfinite(p))):
            raise MeasurementError(f'measurement at t={t_s!r}: non-finite time or position {p}')
        if len(self._window) and t_s <= self._window.newest_t:
            raise MeasurementError(f'measurement at {t_s:.6f} s is not after the last one '
                                   f'({self._window.newest_t:.6f} s)')
        self._window.append(float(t_s), p)

    @property
    def t(self) -> np.ndarray:
        """Times (n,): a view, valid until the next measurement."""
        return self._window.t

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Times (n,) and positions (n, 3): views, valid until the next measurement."""
        return self._window.t, self._window.values

    def __len__(self) -> int:
        return len(self._window)


class HoldPredictor:
    """No prediction: the newest measured position, whatever the time asked."""

    def __init__(self) -> None:
        self._last: np.ndarray | None = None
        self._time: float | None = None

    def update(self, t_s: float, position_m: np.ndarray) -> None:
        p = np.asarray(position_m, dtype=float).reshape(3)
        if not (math.isfinite(t_s) and np.all(np.isfinite(p))):
            raise MeasurementError(f'measurement at t={t_s!r}: non-finite time or position {p}')
        self._time, self._last = float(t_s), p.copy()

    def predict(self, t_s: float) -> np.ndarray:
        if self._last is None:
            return np.zeros(3)
        return self._last.copy()

    def trajectory(self, horizons_s: np.ndarray) -> np.ndarray:
        """Forecasts (3, m) at the newest measurement's time plus each horizon."""
        last = np.zeros(3) if self._last is None else self._last
        return np.repeat(last[:, None], len(horizons_s), axis=1)

    def maintain(self) -> bool:
        return False

    @property
    def last_time_s(self) -> float | None:
        return self._time


class VelocityPredictor:
    """Straight-line fit over the last ``window_s`` of measurements, extrapolated by at most
    ``max_horizon_s`` (beyond it the forecast holds)."""

    def __init__(self, window_s: float = 0.4, max_horizon_s: float = 1.0):
        self.window_s = window_s
        self.max_horizon_s = max_horizon_s
        self._history = _History(window_s)
        self._cache: tuple[Any, np.ndarray, np.ndarray] | None = None

    def update(self, t_s: float, position_m: np.ndarray) -> None:
        self._history.add(t_s, position_m)

    def _line(self) -> tuple[np.ndarray, np.ndarray]:
        """(position at the newest time, velocity) of the straight-line fit."""
        key = (len(self._history), self._history.t[-1])
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1], self._cache[2]
        t, x = self._history.arrays()
        if t.size < 2:
            line = x[-1].copy(), np.zeros(3)
        else:
            dt = t - t[-1]
            centred = dt - dt.mean()
            slope = centred @ (x - x.mean(axis=0)) / max(float(centred @ centred), 1e-12)
            line = x.mean(axis=0) - slope * dt.mean(), slope
        self._cache = (key, *line)
        return line

    def predict(self, t_s: float) -> np.ndarray:
        if not len(self._history):
            return np.zeros(3)
        intercept, slope = self._line()
        horizon = min(max(t_s - self._history.t[-1], 0.0), self.max_horizon_s)
        out: np.ndarray = intercept + slope * horizon
        return out

    def trajectory(self, horizons_s: np.ndarray) -> np.ndarray:
        """Forecasts (3, m) at the newest measurement's time plus each horizon."""
        if not len(self._history):
            return np.zeros((3, len(horizons_s)))
        intercept, slope = self._line()
        h = np.clip(horizons_s, 0.0, self.max_horizon_s)
        out: np.ndarray = intercept[:, None] + slope[:, None] * h[None, :]
        return out

    def maintain(self) -> bool:
        return False

    @property
    def last_time_s(self) -> float | None:
        return float(self._history.t[-1]) if len(self._history) else None


@dataclass(frozen=True)
class RidgeSettings:
    """Settings of :class:`RidgePredictor` (defaults tuned on the KIM liver traces)."""

    grid_s: float = 0.1  # resampling step of the history
    taps: int = 16  # grid points of history per feature vector (1.6 s)
    train_s: float = 40.0  # history the weights are fitted on
    min_train_s: float = 12.0  # history needed before the regression is used
    refit_s: float = 1.0  # how often the weights are refitted
    max_horizon_s: float = 0.8  # farthest horizon trained; beyond it the forecast holds
    horizon_step_s: float = 0.05  # spacing of the trained horizons
    ridge: float = 1e-2  # regularization, relative to the features' mean square
    # Until trained, a straight-line fit extrapolated by at most this much: breathing turns
    # round within a fraction of a second, and a longer extrapolation overshoots each turn.
    fallback_horizon_s: float = 0.2


class RidgePredictor:
    """Linear (ridge) regression of future displacement on resampled recent history."""

    def __init__(self, settings: RidgeSettings = RidgeSettings()):
        self.settings = s = settings
        self._history = _History(s.train_s + s.taps * s.grid_s + s.max_horizon_s + 1.0)
        self._fallback = VelocityPredictor(max_horizon_s=s.fallback_horizon_s)
        self.horizons_s = np.arange(0.0, s.max_horizon_s + 1e-9, s.horizon_step_s)
        self._weights: np.ndarray | None = None  # (taps, horizons)
        self._fitted_at = -math.inf
        self._fit_due = False  # a refit an update left to maintain()
        self._cache: tuple[Any, ...] | None = None
        self._resamplers: dict[bytes, np.ndarray] = {}
        self.fits = 0
        # The training windows, kept incrementally: windows (anchored on a fixed grid of
        # _anchor_step_s) are added as their futures become known and dropped when older
        # than train_s (a window, once complete, never changes), so a refit costs only the
        # new windows, whatever the history. Rows [_head, _tail) of arrays with room for
        # twice the library; compacted when the end is reached.
        self._anchor_step_s = self._library_step_s()
        capacity = 2 * (int(s.train_s / self._anchor_step_s) + 2)
        width = 3 * (s.taps - 1)
        self._lib_anchor = np.empty(capacity)
        self._lib_patterns = np.empty((capacity, width))  # features, (axis, lag) flattened
        self._lib_futures = np.empty((capacity, 3, self.horizons_s.size))
        self._head = self._tail = 0
        self._next_anchor = -math.inf  # index (in anchor steps) of the next window to add

    def _library_step_s(self) -> float:
        """Spacing of the training windows: the grid's."""
        return self.settings.grid_s

    @property
    def trained(self) -> bool:
        return self._weights is not None

    @property
    def last_time_s(self) -> float | None:
        return float(self._history.t[-1]) if len(self._history) else None

    def update(self, t_s: float, position_m: np.ndarray) -> None:
        self._history.add(t_s, position_m)
        self._fallback.update(t_s, position_m)
        self.maintain()  # a refit left due that no tick did: now, before this forecast
        span = self._history.t[-1] - self._history.t[0]
        if span >= self.settings.min_train_s and t_s - self._fitted_at >= self.settings.refit_s:
            self._fit_due = True
            self._fitted_at = t_s

    def maintain(self) -> bool:
        """The refit the last update left due, if any (see :class:`Predictor`)."""
        if not self._fit_due:
            return False
        self._fit_due = False
        self._fit()
        return True

    def _features(self, t: np.ndarray, x: np.ndarray, anchors: np.ndarray) -> np.ndarray:
        """(anchors, axes, taps): displacement of each lag point relative to the anchor."""
        s = self.settings
        lags = anchors[:, None] - s.grid_s * np.arange(s.taps)[None, :]  # (a, taps)
        values = np.stack([np.interp(lags, t, x[:, k]) for k in range(3)], axis=1)  # (a, 3, taps)
        out: np.ndarray = values - values[:, :, :1]
        return out

    def _examples(self, t: np.ndarray, x: np.ndarray,
                  anchors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Features (a, 3, taps-1) and future displacements (a, 3, horizons) at anchors."""
        feats = self._features(t, x, anchors)[:, :, 1:]  # the anchor's own entry is zero
        future = anchors[:, None] + self.horizons_s[None, :]
        targets = np.stack([np.interp(future, t, x[:, k]) for k in range(3)], axis=1)
        anchor_values = np.stack([np.interp(anchors, t, x[:, k]) for k in range(3)], axis=1)
        return feats, targets - anchor_values[:, :, None]

    def _fit(self) -> None:
        s = self.settings
        rows = self._grow_library()
        if rows is None:
            return
        # One model for the three axes (pooled rows): breathing has one shape in every
        # direction, and pooling triples the data the weights are fitted on.
        design = self._lib_patterns[rows].reshape(-1, s.taps - 1)
        design = np.column_stack([design, np.ones(len(design))])
        y = self._lib_futures[rows].reshape(-1, self.horizons_s.size)
        gram = design.T @ design
        # Shrink the lag weights relative to their features' mean square; not the bias.
        scale = max(float(np.diag(gram)[:-1].mean()), 1e-18)
        shrink = np.full(gram.shape[0], s.ridge * scale)
        shrink[-1] = 1e-12 * gram[-1, -1]
        gram[np.diag_indices_from(gram)] += shrink
        self._weights = np.linalg.solve(gram, design.T @ y)
        self.fits += 1

    def _grow_library(self) -> slice | None:
        """Add the windows whose futures are now measured, drop those older than
        train_s; the rows of the library (None while it has fewer than 5)."""
        s = self.settings
        step = self._anchor_step_s
        t, x = self._history.arrays()
        newest = t[-1]
        first = max(t[0] + (s.taps - 1) * s.grid_s, newest - s.train_s)
        last = newest - s.max_horizon_s
        start = max(math.ceil(first / step - 1e-9), self._next_anchor)
        stop = math.floor(last / step + 1e-9)
        if stop >= start:
            anchors = np.arange(start, stop + 1) * step
            feats, targets = self._examples(t, x, anchors)
            self._append(anchors, feats.reshape(len(anchors), -1), targets)
            self._next_anchor = stop + 1
        while self._head < self._tail and self._lib_anchor[self._head] < first - 1e-9:
            self._head += 1
        if self._tail - self._head < 5:
            return None
        return slice(self._head, self._tail)

    def _append(self, anchors: np.ndarray, patterns: np.ndarray, futures: np.ndarray) -> None:
        n = len(anchors)
        if self._tail + n > len(self._lib_anchor):
            kept = slice(self._head, self._tail)
            size = self._tail - self._head
            for array in self._library_arrays():
                array[:size] = array[kept].copy()
            self._head, self._tail = 0, size
            if size + n > len(self._lib_anchor):  # more new windows than the room: keep the newest
                anchors, patterns, futures = anchors[-(len(self._lib_anchor) - size):], \
                    patterns[-(len(self._lib_anchor) - size):], futures[-(len(self._lib_anchor) - size):]
                n = len(anchors)
        rows = slice(self._tail, self._tail + n)
        self._lib_anchor[rows] = anchors
        self._lib_patterns[rows] = patterns
        self._lib_futures[rows] = futures
        self._appended(rows, patterns)
        self._tail += n

    def _library_arrays(self) -> list[np.ndarray]:
        """The arrays of the library, row by row (compacted together)."""
        return [self._lib_anchor, self._lib_patterns, self._lib_futures]

    def _appended(self, rows: slice, patterns: np.ndarray) -> None:
        """Hook: ``patterns`` were stored at ``rows``."""

    def _newest_features(self) -> tuple[np.ndarray, np.ndarray]:
        t, x = self._history.arrays()
        return self._features(t, x, t[-1:])[0, :, 1:], x[-1].copy()

    def _horizon(self, t_s: float) -> float:
        newest = float(self._history.t[-1])
        return min(max(t_s - newest, 0.0), self.settings.max_horizon_s)

    def trajectory(self, horizons_s: np.ndarray) -> np.ndarray:
        """Forecasts (3, m) at the newest measurement's time plus each horizon."""
        if not len(self._history):
            return np.zeros((3, len(horizons_s)))
        if self._weights is None:
            return self._fallback.trajectory(horizons_s)
        newest, ahead = self._forecasts()
        out: np.ndarray = newest[:, None] + ahead @ self._resampler(horizons_s)
        return out

    def _resampler(self, horizons_s: np.ndarray) -> np.ndarray:
        """The matrix that takes forecasts at the trained horizons to ``horizons_s``
        (cached: the adaptive predictor asks for the same horizons after every sample)."""
        key = np.asarray(horizons_s, dtype=float).tobytes()
        matrix = self._resamplers.get(key)
        if matrix is None:
            if len(self._resamplers) > 8:
                self._resamplers.clear()
            matrix = self._resamplers[key] = resampling_matrix(self.horizons_s, horizons_s)
        return matrix

    def _forecasts(self) -> tuple[np.ndarray, np.ndarray]:
        key = (len(self._history), self._history.t[-1], self.fits)
        if self._cache is None or self._cache[0] != key:
            feats, newest = self._newest_features()
            self._cache = (key, newest, self._ahead(feats))
        return self._cache[1], self._cache[2]

    def predict(self, t_s: float) -> np.ndarray:
        if not len(self._history):
            return np.zeros(3)
        if self._weights is None:
            return self._fallback.predict(t_s)
        key = (len(self._history), self._history.t[-1], self.fits)
        if self._cache is None or self._cache[0] != key:
            # The forecasts at the trained horizons change only with a new measurement or
            # a refit; the control loop asks far more often than the imaging system measures.
            feats, newest = self._newest_features()
            self._cache = (key, newest, self._ahead(feats))
        _, newest, ahead = self._cache
        horizon = self._horizon(t_s)
        out: np.ndarray = newest + np.array([np.interp(horizon, self.horizons_s, row) for row in ahead])
        return out

    def _ahead(self, feats: np.ndarray) -> np.ndarray:
        """Displacements (3, horizons) forecast from the newest features (3, taps-1)."""
        out: np.ndarray = np.column_stack([feats, np.ones(3)]) @ self._weights
        return out


@dataclass(frozen=True)
class PatternSettings(RidgeSettings):
    """Settings of :class:`PatternPredictor` (defaults tuned on the KIM liver traces)."""

    grid_s: float = 0.2
    taps: int = 10  # 2 s of history per pattern
    train_s: float = 600.0  # every breath of the last 10 min is a candidate pattern
    min_train_s: float = 6.0
    neighbours: int = 30
    local_ridge: float = 1.0  # regularization of the local slopes, relative
    # Spacing of the past windows in the library. Finer than the grid: a window starting
    # between two samples is a different interpolation of them, and with 5 Hz imaging the
    # denser library finds closer neighbours (measured on the liver traces: 0.1 s → 0.025 s
    # raised the median reduction at 0.2 s latency by about 0.5 points).
    anchor_step_s: float = 0.025


class PatternPredictor(RidgePredictor):
    """Nearest-neighbour regression (pattern matching) on the same resampled history.

    The recent history, as displacements relative to the newest sample (3 axes × taps),
    is compared with every past window of the last ``train_s`` (anchors every
    ``anchor_step_s``); the forecast is what followed the ``neighbours`` most similar windows, from an
    inverse-distance-weighted local linear fit around the query. Breathing repeats its own
    shape from cycle to cycle, which one global linear filter of a few taps only
    approximates.
    """

    settings: PatternSettings

    def __init__(self, settings: PatternSettings = PatternSettings()) -> None:
        super().__init__(settings)
        self._patterns: np.ndarray | None = None
        self._futures: np.ndarray | None = None
        # Per window, its squared norm and, for the search's lower bound (see _nearest),
        # its coordinates C on a fixed orthonormal basis and −|C|²/2, as the columns of an
        # array (basis + 1, windows): one product with (c, 1) gives c·C − |C|²/2 for all.
        self._basis = projection_basis(settings.taps - 1)
        capacity = len(self._lib_anchor)
        self._lib_norms = np.empty(capacity)
        self._lib_bound = np.empty((self._basis.shape[1] + 1, capacity))
        self._norms: np.ndarray | None = None
        self._bound: np.ndarray | None = None
        self._kth_distance = math.inf  # the last query's k-th nearest distance (see _nearest)
        self.searched = 0  # windows whose distance the last search computed

    def _library_arrays(self) -> list[np.ndarray]:
        # The bound's array by window (a view): compacted along its columns.
        return [*super()._library_arrays(), self._lib_norms, self._lib_bound.T]

    def _appended(self, rows: slice, patterns: np.ndarray) -> None:
        coords = patterns @ self._basis
        self._lib_norms[rows] = (patterns ** 2).sum(axis=1)
        self._lib_bound[:-1, rows] = coords.T
        self._lib_bound[-1, rows] = -0.5 * (coords ** 2).sum(axis=1)

    def _library_step_s(self) -> float:
        """Spacing of the library's windows: finer than the grid (see PatternSettings)."""
        return self.settings.anchor_step_s

    def _fit(self) -> None:
        rows = self._grow_library()
        if rows is None:
            return
        self._patterns, self._futures = self._lib_patterns[rows], self._lib_futures[rows]
        self._norms, self._bound = self._lib_norms[rows], self._lib_bound[:, rows]
        self._weights = self._patterns  # marks the predictor trained
        self.fits += 1

    def _nearest(self, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The k windows nearest ``query``: (indices, offsets p − q (k, d), |p − q|² (k,)).

        Exact, without computing every distance: the coordinates on an orthonormal basis
        give a lower bound of each distance (|p − q|² >= |B·(p − q)|²), and successive
        queries have neighbours at similar distances. So the windows whose bound is within
        a few times the last query's k-th distance are the candidates, their distances are
        computed, and when at least k are within that radius the k nearest all are (every
        other window is farther). Otherwise every distance is computed. On the liver
        traces the bound leaves about 1 % of the windows (6 coordinates of 27).
        """
        assert self._patterns is not None and self._norms is not None
        assert self._bound is not None
        if math.isfinite(self._kth_distance):
            radius = _NEIGHBOUR_BOUND_FACTOR * self._kth_distance
            c = np.append(query @ self._basis, 1.0)
            # |C − c|² <= radius  ⇔  c·C − |C|²/2 >= (|c|² − radius)/2; the slack is far
            # above the rounding of this difference of norms, so no candidate is lost.
            level = 0.5 * (float(c[:-1] @ c[:-1]) - radius) - (1e-6 * radius + 1e-18)
            candidates = np.flatnonzero(c @ self._bound >= level)
            # Past a share of the library, gathering the candidates costs more than
            # computing every distance (a breath hold: many windows alike).
            if k <= candidates.size <= _DENSE_SHARE * self._patterns.shape[0]:
                offsets = self._patterns[candidates] - query
                distance = (offsets ** 2).sum(axis=1)
                if np.count_nonzero(distance <= radius) >= k:
                    chosen = np.argpartition(distance, k - 1)[:k]
                    self.searched = candidates.size
                    return candidates[chosen], offsets[chosen], distance[chosen]
        score = self._norms - 2.0 * (self._patterns @ query)  # distance − |q|²
        nearest: np.ndarray = np.argpartition(score, k - 1)[:k]
        offsets = self._patterns[nearest] - query
        self.searched = score.size
        return nearest, offsets, (offsets ** 2).sum(axis=1)

    def _ahead(self, feats: np.ndarray) -> np.ndarray:
        assert self._patterns is not None and self._futures is not None
        s = self.settings
        query = feats.reshape(-1)
        k = min(int(s.neighbours), self._patterns.shape[0])
        nearest, offsets, distance = self._nearest(query, k)
        self._kth_distance = float(distance.max())
        weights = 1.0 / (distance + distance.min() + 1e-18)
        # A weighted local linear fit around the query (a ridge on the slopes), whose value
        # at the query is the forecast: less biased than the neighbours' mean where the
        # query lies off-centre among them.
        design = np.column_stack([np.ones(k), offsets])
        weighted = design * weights[:, None]
        gram = design.T @ weighted
        diagonal = gram.reshape(-1)[gram.shape[0] + 1::gram.shape[0] + 1]  # the slopes'
        diagonal += s.local_ridge * (float(diagonal.mean()) + 1e-18)
        # Only the intercept is the forecast: e₀ᵀ G⁻¹ (DᵀW) T = (W D G⁻¹ e₀)ᵀ T, G symmetric,
        # which is one solve with one right-hand side instead of one per horizon and axis.
        unit = np.zeros(gram.shape[0])
        unit[0] = 1.0
        out: np.ndarray = (weighted @ np.linalg.solve(gram, unit)) @ \
            self._futures[nearest].reshape(k, -1)
        return out.reshape(3, -1)


#: The pattern search looks first within this many times the last query's k-th distance.
_NEIGHBOUR_BOUND_FACTOR = 3.0
#: Above this share of the library as candidates, the search computes every distance.
_DENSE_SHARE = 0.25


def projection_basis(lags: int) -> np.ndarray:
    """An orthonormal basis (3·lags, 6) of the pattern search's lower bound: per axis the
    mean and the linear trend of the displacements over the lags. Fixed, not fitted: the
    bound is exact for any orthonormal basis, and a window of breathing is mostly its
    level and slope (these six coordinates leave about 1 % of the liver windows as
    candidates; three principal components of the library, fitted, leave a similar share)."""
    columns = []
    for axis in range(3):
        for power in range(2):
            column = np.zeros(3 * lags)
            column[axis * lags:(axis + 1) * lags] = np.arange(1.0, lags + 1.0) ** power
            columns.append(column)
    basis, _ = np.linalg.qr(np.column_stack(columns))
    out: np.ndarray = basis
    return out


@dataclass(frozen=True)
class AdaptiveSettings:
    """Settings of :class:`AdaptivePredictor`."""

    experts: tuple[str, ...] = ('none', 'velocity', 'ridge', 'pattern')
    memory_s: float = 20.0  # time constant of the experts' running error (chosen by LOTO CV)
    power: float = 2.0  # weight ∝ (running mean square error) ** -power
    max_horizon_s: float = 1.0  # farthest horizon forecast; beyond it the forecast holds
    horizon_step_s: float = 0.05
    # A sample whose innovation (against the forecast for its time) exceeds both
    # glitch_ratio × the running innovation RMS and glitch_floor_m is not extrapolated:
    # the forecast holds it until the next sample shows whether the motion goes on.
    glitch_ratio: float = 4.0
    glitch_floor_m: float = 1.5e-3


#: Added to the experts' mean square errors before they are compared, m².
_MSE_FLOOR_M2 = 1e-12


class AdaptivePredictor:
    """Competing predictors weighted online by their recent error at the horizon asked.

    Every expert sees every measurement. After each one the predictor stores each expert's
    forecast over the horizons ``0 … max_horizon_s``; when later measurements cover the time
    an earlier forecast was for (the newest measurement's time plus the horizon the
    controller has been asking for), its squared error enters the expert's running mean
    (time constant ``memory_s``), and the forecast is the experts' mean weighted by that
    error to the power ``-power``. The no-prediction expert (``none``) is always one of them:
    where forecasting does not pay (a breath hold, erratic breathing) its weight takes over,
    so the forecast is not much worse than holding the newest position (after Ernst et al.'s
    Fast-Lane idea of running competing predictors and choosing per signal, and weighting
    by recent error as online learning does).

    A glitch guard: a measurement far off the forecast for its own time (see
    :class:`AdaptiveSettings`) is followed but not extrapolated, and not yet learnt from:
    until the next measurement the forecast is that position held, so a single wild sample
    cannot throw the couch beyond it. The next measurement decides: nearer the suspect than
    the forecast made before it, the motion went on and both are taken (a real transient,
    learnt one sample late); otherwise the suspect was an isolated glitch and is forgotten.
    """

    def __init__(self, settings: AdaptiveSettings = AdaptiveSettings()) -> None:
        self.settings = s = settings
        names = [predictor_name(e) for e in s.experts]
        if 'none' not in names:
            names.insert(0, 'none')
        if len(set(names)) != len(names) or 'adaptive' in names:
            raise SettingsError(f'adaptive predictor: experts {list(s.experts)} repeat or nest')
        if not (s.memory_s > 0.0 and s.power >= 0.0 and s.max_horizon_s > 0.0
                and 0.0 < s.horizon_step_s <= s.max_horizon_s):
            raise SettingsError(f'adaptive predictor: invalid settings {s}')
        self.names = tuple(names)
        self.experts: list[Predictor] = [make_predictor(n) for n in names]
        self.horizons_s = np.arange(0.0, s.max_horizon_s + 1e-9, s.horizon_step_s)
        n = len(names)
        self.mse = np.full(n, np.nan)  # running mean square error per expert, m²
        self.weights = np.zeros(n)
        self.weights[0] = 1.0
        self._grid = np.zeros((3, self.horizons_s.size))  # blended forecast at horizons
        self._pending: deque[tuple[float, np.ndarray]] = deque()  # (target time, (n, 3))
        self._recent = SampleWindow(math.inf, 3, max_count=64)  # the newest measurements
        self._asked_s = 0.25  # running mean of the horizon the controller asks for, s
        self._innovation_ms = np.nan
        self._suspect: tuple[float, np.ndarray] | None = None
        self.glitches = 0  # samples held as suspect
        self.dropped = 0  # of those, found to be isolated glitches and forgotten

    @property
    def last_time_s(self) -> float | None:
        if self._suspect is not None:
            return self._suspect[0]
        return self._recent.newest_t if len(self._recent) else None

    def update(self, t_s: float, position_m: np.ndarray) -> None:
        p = np.asarray(position_m, dtype=float).reshape(3)
        if not (math.isfinite(t_s) and np.all(np.isfinite(p))):
            raise MeasurementError(f'measurement at t={t_s!r}: non-finite time or position {p}')
        newest = self.last_time_s
        if newest is not None and t_s <= newest:
            raise MeasurementError(f'measurement at {t_s:.6f} s is not after the last one '
                                   f'({newest:.6f} s)')
        if self._suspect is not None:
            # The sample after a suspect one tells: nearer the suspect than the forecast
            # made before it, the motion went on (a real transient, one sample late);
            # otherwise the suspect was an isolated glitch and is forgotten.
            suspect_t, suspect = self._suspect
            self._suspect = None
            expected = self._blended(t_s - self._recent.newest_t)
            if float(((p - suspect) ** 2).sum()) <= float(((p - expected) ** 2).sum()):
                self._feed(suspect_t, suspect)
            else:
                self.dropped += 1
            self._feed(t_s, p)
            return
        if len(self._recent) and self._is_glitch(t_s, p):
            self._suspect = (float(t_s), p.copy())
            self.glitches += 1
            return
        self._feed(t_s, p)

    def _is_glitch(self, t_s: float, p: np.ndarray) -> bool:
        """Is ``p`` far off the forecast for its time (and the running innovation RMS)?"""
        s = self.settings
        dt = t_s - self._recent.newest_t
        innovation = float(((p - self._blended(dt)) ** 2).sum())
        if not math.isfinite(self._innovation_ms):
            self._innovation_ms = innovation
            return False
        limit = max(s.glitch_ratio ** 2 * self._innovation_ms, s.glitch_floor_m ** 2)
        self._innovation_ms += min(dt / s.memory_s, 1.0) * (min(innovation, limit)
                                                            - self._innovation_ms)
        return innovation > limit

    def maintain(self) -> bool:
        """One expert's due work (the first that has some): one refit per call, so that
        the refits of several experts fall on different ticks."""
        for expert in self.experts:  # (a loop: any() over a generator costs more per tick)
            if expert.maintain():
                return True
        return False

    @property
    def guarded(self) -> bool:
        """True while a suspect sample waits for the next one (the forecast holds it)."""
        return self._suspect is not None

    def _feed(self, t_s: float, p: np.ndarray) -> None:
        """A measurement taken: to every expert, the scores and the blended forecast."""
        s = self.settings
        for expert in self.experts:
            expert.update(t_s, p)
        self._recent.append(float(t_s), p)
        self._score()
        forecasts = np.stack([e.trajectory(self.horizons_s) for e in self.experts])  # (n, 3, h)
        at = self._asked_s
        if at <= s.max_horizon_s:
            self._pending.append((t_s + at, self._interp(forecasts, at)))
        self._reweight()
        self._grid = np.tensordot(self.weights, forecasts, axes=1)

    def _interp(self, grid: np.ndarray, horizon_s: float) -> np.ndarray:
        """Rows of ``grid`` (…, horizons) at ``horizon_s`` (linear; the grid is uniform)."""
        s = self.settings
        where = min(max(horizon_s, 0.0), s.max_horizon_s) / s.horizon_step_s
        i = min(int(where), self.horizons_s.size - 2)
        f = where - i
        out: np.ndarray = grid[..., i] * (1.0 - f) + grid[..., i + 1] * f
        return out

    def _blended(self, horizon_s: float) -> np.ndarray:
        return self._interp(self._grid, horizon_s)

    def trajectory(self, horizons_s: np.ndarray) -> np.ndarray:
        """Forecasts (3, m) at the newest measurement's time plus each horizon."""
        if self._suspect is not None:
            return np.repeat(self._suspect[1][:, None], len(horizons_s), axis=1)
        h = np.clip(horizons_s, 0.0, self.settings.max_horizon_s)
        out: np.ndarray = np.stack([np.interp(h, self.horizons_s, row) for row in self._grid])
        return out

    def _score(self) -> None:
        """Score the stored forecasts whose time the measurements now cover."""
        t, x = self._recent.t, self._recent.values
        newest = float(t[-1])
        while self._pending and self._pending[0][0] <= newest:
            target, forecasts = self._pending.popleft()
            if target < t[0]:
                continue
            truth = np.array([np.interp(target, t, x[:, k]) for k in range(3)])
            error = ((forecasts - truth) ** 2).sum(axis=1)
            gain = min(self._sample_s() / self.settings.memory_s, 1.0)
            fresh = np.isnan(self.mse)
            self.mse[fresh] = error[fresh]
            self.mse[~fresh] += gain * (error[~fresh] - self.mse[~fresh])

    def _sample_s(self) -> float:
        n = len(self._recent)
        if n < 2:
            return 0.2
        return (self._recent.newest_t - self._recent.oldest_t) / (n - 1)

    def _reweight(self) -> None:
        if np.all(np.isnan(self.mse)):
            return
        mse = np.where(np.isnan(self.mse), np.nanmax(self.mse), self.mse)
        # Relative to the best, with a floor of (1 µm)²: experts that all forecast a still
        # target exactly weigh alike instead of dividing zero by zero.
        mse = mse + _MSE_FLOOR_M2
        w = (mse / float(mse.min())) ** -self.settings.power
        self.weights = w / w.sum()

    def predict(self, t_s: float) -> np.ndarray:
        if not len(self._recent):
            return np.zeros(3) if self._suspect is None else self._suspect[1].copy()
        horizon = t_s - self._recent.newest_t
        # The horizon the controller asks for, to score the experts at it.
        self._asked_s += 0.01 * (min(max(horizon, 0.0), self.settings.max_horizon_s)
                                 - self._asked_s)
        if self._suspect is not None:
            return self._suspect[1].copy()
        return self._blended(horizon)


PREDICTORS: dict[str, type[Any]] = {
    'none': HoldPredictor, 'velocity': VelocityPredictor, 'ridge': RidgePredictor,
    'pattern': PatternPredictor, 'adaptive': AdaptivePredictor}
#: Former names, still accepted.
PREDICTOR_ALIASES = {'hold': 'none'}


def predictor_name(kind: str) -> str:
    """The name in ``PREDICTORS`` of ``kind`` (a name or an alias).

    Raises:
        SettingsError: (a ValueError) for an unknown name.
    """
    kind = PREDICTOR_ALIASES.get(kind, kind)
    if kind not in PREDICTORS:
        raise SettingsError(f'unknown predictor {kind!r}; known: {", ".join(PREDICTORS)}')
    return kind


def make_predictor(kind: str, **options: Any) -> Predictor:
    """A fresh predictor by name: ``none``, ``velocity``, ``ridge`` or ``pattern``.

    ``options`` set the predictor's settings by name (the fields of its settings class, or
    the velocity predictor's arguments); an unknown or ill-typed option raises SettingsError.
    """
    name = predictor_name(kind)
    cls = PREDICTORS[name]
    try:
        if cls is HoldPredictor:
            if options:
                raise TypeError(f'takes no options, got {sorted(options)}')
            predictor: Predictor = HoldPredictor()
        elif cls is VelocityPredictor:
            predictor = VelocityPredictor(**{k: float(v) for k, v in options.items()})
        else:
            settings_cls = {PatternPredictor: PatternSettings, RidgePredictor: RidgeSettings,
                            AdaptivePredictor: AdaptiveSettings}[cls]
            if 'experts' in options:
                options = {**options, 'experts': tuple(options['experts'])}
            predictor = cls(settings_cls(**options))
    except TypeError as err:
        raise SettingsError(f'predictor {name!r}: {err}') from err
    return predictor
