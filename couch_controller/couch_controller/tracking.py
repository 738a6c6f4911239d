"""Tumour tracking: move the table top against the tumour's motion, ahead of the latency.

The tracking controller receives tumour displacements (from their planned position, in
``iec_fixed``, stamped with the time they were true) and, at its own control rate, returns
the table-top pose reference: the baseline pose (where the setup correction left the
couch) shifted by minus the tumour displacement in the tracked directions, forecast by a
predictor to about the time at which the couch will have got there (now plus
``lead_fraction`` of the couch's response lag). The lag is a parameter and is re-estimated
online from the measured couch pose against the reference (:class:`LagEstimator`). With a
:class:`ResponseInverse` (the default of :func:`make_tracking`) the couch's own response is
identified and inverted, so that the lag left to forecast over is only the imaging latency
and a small transport delay. A :class:`LoopGuard` weighs how much of the prediction's
correction to the hold reference is commanded, by the loops' outcomes, so that tracking is
not worse than holding the newest position. The tracking error is the tumour position relative to the
beam: its displacement plus the couch's displacement from the baseline.

:func:`make_tracking` builds the controller from :class:`TrackingOptions`; the controller
node and the offline evaluator both use it, so the live loop and the offline one are the
same.

Pure numpy, no ROS; times are arguments.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Generator, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from couch_controller.errors import SettingsError
from couch_controller.prediction import Predictor, make_predictor
from couch_controller.window import SampleWindow

#: Direction names and their iec_fixed axes.
AXES = {'lateral': 0, 'longitudinal': 1, 'vertical': 2}
#: How far ahead of the couch's lag the forecast is asked for. A forecast errs more the
#: farther it looks; leading by somewhat less than the lag trades a little lag for less
#: forecast error (on the liver traces at 0.2 s latency: 0.85 → +0.3 points of median
#: reduction against 1.0; 0.7 and 1.15 were worse).
LEAD_FRACTION = 0.85
#: The predictor tracking uses unless told.
DEFAULT_PREDICTOR = 'adaptive'
#: With the response inverse: the lag it leaves (initial value of its estimate), s, and how
#: far ahead of it the forecast is asked for (chosen by leave-one-trace-out
#: cross-validation on the liver traces, see the README).
RESIDUAL_LAG_S = 0.02
RESIDUAL_LEAD_FRACTION = 1.0
#: Largest lag the estimate may reach, s. Where the couch runs into its speed or
#: acceleration limits it falls behind the reference by more than its lag, and an estimate
#: that follows makes the forecast look farther ahead (on two external-marker traces of
#: fast breathing the estimate after the inverse ran to 0.6 s, and tracking fell 1.5 and 3.9
#: points below holding). A bound of 0.15 s after the inverse halved those losses but cost
#: the 0.2 s latency's median 0.2 points; leave-one-trace-out over the 24 shared traces
#: chose 0.6 s (bench/tracking_cv_max_lag.yaml, doc/tracking.md).
MAX_LAG_S = 0.6
#: Without it: the couch's response lag at breathing frequencies (the hexapod's is about
#: 0.2 s; the online estimate takes over after a few seconds), s.
UNCOMPENSATED_LAG_S = 0.2
#: Initial time constants of the response inverse, s, until identified: the Protura model's
#: longitudinal legs (T1 = (c + kd)/kp, T2 = kd/kp with Jöhl et al.'s fitted gains).
RESPONSE_T1_S = 0.29
RESPONSE_T2_S = 0.15
#: The loop guard's memory and warm-up, s (LoopGuard; a memory of 0 turns it off): chosen
#: by leave-one-trace-out over the 24 shared traces among the choices never more than 1
#: point below holding (bench/tracking_cv_guard.yaml, the README).
GUARD_MEMORY_S = 30.0
GUARD_WARMUP_S = 40.0
#: The paper's tracked directions (Jöhl et al. tracked longitudinal and vertical motion).
DEFAULT_DIRECTIONS = ('longitudinal', 'vertical')
#: Half the span of the central difference that gives the forecast's rate, s.
_RATE_STEP_S = 0.02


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


#: What ``next`` returns from a generator that has ended (see Staged).
_DONE = object()


class Staged:
    """Work done in stages, one per :meth:`step`: a generator that yields between them.

    The tracking loop's refits run so (on ticks with time to spare), and no tick holds a
    whole refit.
    """

    def __init__(self) -> None:
        self._work: Iterator[None] | None = None

    @property
    def busy(self) -> bool:
        return self._work is not None

    def start(self, work: Iterator[None]) -> None:
        self._work = work

    def step(self) -> bool:
        """Run the next stage; True when the work has ended (this call found no stage left)."""
        if self._work is None:
            return False
        if next(self._work, _DONE) is _DONE:
            self._work = None
            return True
        return False


class LagEstimator:
    """The couch's response lag: the shift that best aligns measured with reference motion.

    Keeps ``window_s`` of (time, reference translation, measured translation) and, every
    ``every_s``, finds the delay d in [0, ``max_lag_s``] minimizing the mean squared
    difference between measured(t) and reference(t − d) (grid of ``resolution_s``, then a
    parabola through the best three points). The estimate changes only while the reference
    moves more than ``min_motion_m`` (RMS); otherwise the last one holds. A fit runs in
    four stages (one per axis, then the estimate), on observations with time to ``spare``.
    """

    def __init__(self, initial_s: float, window_s: float = 20.0, max_lag_s: float = 0.6,
                 resolution_s: float = 0.01, every_s: float = 2.0, min_motion_m: float = 5e-4):
        if not (math.isfinite(max_lag_s) and max_lag_s > 0.0):
            raise SettingsError(f'largest lag {max_lag_s!r} s: a positive number expected')
        if not (math.isfinite(initial_s) and 0.0 <= initial_s <= max_lag_s):
            raise SettingsError(f'initial lag {initial_s!r} s outside [0, {max_lag_s}] s')
        self.estimate_s = float(initial_s)
        self.window_s, self.max_lag_s = window_s, max_lag_s
        self.resolution_s, self.every_s, self.min_motion_m = resolution_s, every_s, min_motion_m
        self._samples = SampleWindow(window_s, 6)  # (reference, measured) translations
        self._last_fit = -math.inf
        self._fit = Staged()
        self.updates = 0

    def observe(self, t_s: float, reference_m: np.ndarray, measured_m: np.ndarray,
                spare: bool = True) -> float:
        """Add one sample; returns the current estimate, s."""
        samples = self._samples
        if len(samples) and t_s <= samples.newest_t:
            return self.estimate_s
        samples.append(float(t_s), reference_m, measured_m)
        if not spare:
            return self.estimate_s
        if (not self._fit.busy and t_s - self._last_fit >= self.every_s
                and samples.newest_t - samples.oldest_t > 2 * self.max_lag_s):
            self._last_fit = t_s
            self._fit.start(self._fit_stages())
        self._fit.step()
        return self.estimate_s

    def _fit_stages(self) -> Iterator[None]:
        # The window as it is now (the samples' arrays are views the next append moves).
        t, values = self._samples.t.copy(), self._samples.values.copy()
        ref, meas = values[:, :3], values[:, 3:]
        if float(np.sqrt(((ref - ref.mean(axis=0)) ** 2).sum(axis=1).mean())) < self.min_motion_m:
            return
        # Every fourth sample is enough for the cost (the signals are smooth at 100 Hz).
        valid = np.flatnonzero(t >= t[0] + self.max_lag_s)[::4]
        lags = np.arange(0.0, self.max_lag_s + 1e-12, self.resolution_s)
        at = t[valid][None, :] - lags[:, None]  # (lags, samples): every delay at once
        costs = np.zeros(lags.size)
        for k in range(3):
            costs += ((meas[valid, k][None, :] - np.interp(at, t, ref[:, k])) ** 2).mean(axis=1)
            yield
        best = int(np.argmin(costs))
        estimate = lags[best]
        if 0 < best < lags.size - 1:
            c0, c1, c2 = costs[best - 1:best + 2]
            curvature = c0 - 2.0 * c1 + c2
            if curvature > 0.0:
                estimate += 0.5 * self.resolution_s * (c0 - c2) / curvature
        self.estimate_s = float(min(max(estimate, 0.0), self.max_lag_s))
        self.updates += 1


class ResponseInverse:
    """The couch's identified response, inverted: references that make it arrive on time.

    The couch answers a translation reference r with its own internal controller; per axis
    its response y is close to a first-order lag with a zero (a PD position loop against
    viscous friction: Jöhl et al.'s model, whose base-leg joints give T1 = (c + kd)/kp and
    T2 = kd/kp)::

        T1·ẏ + y = T2·ṙ + r

    Commanding r with T2·ṙ + r = T1·ḋ + d makes y follow the desired trajectory d without
    that lag, as long as r keeps within the couch's speed and acceleration limits. So the
    forecast is needed only as far ahead as the imaging latency and the small delay left
    (see TrackingController), not also over the couch's own lag.

    T1 and T2 are identified online from the commanded and measured translations, per axis,
    by an output-error fit (see :meth:`_best_model_stages`), in stages over the observations
    that have time to spare (see :meth:`observe`). They are
    refitted every ``every_s`` from the last ``window_s`` (once it spans ``4 × segment_s``)
    while the axis moves more than ``min_motion_m`` (RMS), and kept within [0, ``max_s``]
    with T2 <= T1; until then the initial values hold.
    """

    def __init__(self, t1_s: float = RESPONSE_T1_S, t2_s: float = RESPONSE_T2_S, window_s: float = 30.0,
                 segment_s: float = 1.0, every_s: float = 5.0, max_s: float = 1.0,
                 min_motion_m: float = 3e-4, identify: bool = True):
        if not (math.isfinite(t1_s) and math.isfinite(t2_s) and 0.0 <= t2_s <= t1_s <= max_s):
            raise SettingsError(f'response time constants T1={t1_s!r} s, T2={t2_s!r} s: '
                                f'0 <= T2 <= T1 <= {max_s} s expected')
        self.t1_s = np.full(3, float(t1_s))
        self.t2_s = np.full(3, float(t2_s))
        self.delay_s = np.zeros(3)  # the transport delay the fit found, s
        self.window_s, self.segment_s, self.every_s = window_s, segment_s, every_s
        self.max_s, self.min_motion_m, self.identify = max_s, min_motion_m, identify
        self._samples = SampleWindow(window_s, 6)  # (commanded, measured) translations
        self._last_fit = -math.inf
        self._refit = Staged()  # the refit under way (see observe)
        self._lag_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # see _lags
        self._gain_cache: tuple[tuple[float, bytes], np.ndarray] | None = None
        self._state: np.ndarray | None = None  # the filter's last output r, m
        self._state_t = 0.0
        self.fits = 0

    def reset(self) -> None:
        """Forget the filter's state (a new tracking run); the identified model stays."""
        self._state = None

    def reference(self, t_s: float, desired_m: np.ndarray, desired_rate_m_s: np.ndarray) -> np.ndarray:
        """The reference (3,) to command at ``t_s`` for the desired position and rate."""
        target = np.asarray(desired_m, dtype=float) + self.t1_s * np.asarray(desired_rate_m_s)
        if self._state is None or t_s <= self._state_t:
            # The first reference: start the filter on its steady state for this target.
            out = target if self._state is None else self._state
        else:
            out = self._state + self._gain(t_s - self._state_t) * (target - self._state)
        self._state, self._state_t = out.copy(), float(t_s)
        result: np.ndarray = out
        return result

    def _gain(self, dt: float) -> np.ndarray:
        """The filter's gain per axis over ``dt`` (cached: the control period is fixed)."""
        key = (dt, self.t2_s.tobytes())
        if self._gain_cache is None or self._gain_cache[0] != key:
            gain = np.array([-math.expm1(-dt / t2) if t2 > 1e-6 else 1.0 for t2 in self.t2_s])
            self._gain_cache = (key, gain)
        return self._gain_cache[1]

    def observe(self, t_s: float, commanded_m: np.ndarray, measured_m: np.ndarray,
                spare: bool = True) -> None:
        """The commanded and the measured translation (3,) at ``t_s``.

        A refit runs in stages, one per observation that has time to ``spare`` (the
        tracking loop passes False on a tick that brought a measurement, whose forecast
        costs most): per axis the resampling, the candidates' filtering, then each
        transport delay. So no tick holds more than a fraction of a refit (at most about
        0.5 ms of 1.3 ms per axis here, once the window's length is known).
        """
        samples = self._samples
        if not self.identify or (len(samples) and t_s <= samples.newest_t):
            return
        samples.append(float(t_s), commanded_m, measured_m)
        if not spare:
            return
        if not self._refit.busy and (t_s - self._last_fit >= self.every_s
                                     and samples.newest_t - samples.oldest_t >= 4 * self.segment_s):
            self._last_fit = t_s
            self._refit.start(self._refit_stages())
        if self._refit.step():
            self.fits += 1

    def _refit_stages(self) -> Iterator[None]:
        """The refit of the three axes, yielding between stages (see observe)."""
        for k in range(3):
            t, values = self._samples.t, self._samples.values
            # Resampled at the fit's step: the responses are smooth at breathing frequencies.
            grid = np.arange(t[0], t[-1], _FIT_STEP_S)
            rk, yk = np.interp(grid, t, values[:, k]), np.interp(grid, t, values[:, 3 + k])
            if float(np.sqrt(((yk - yk.mean()) ** 2).mean())) >= self.min_motion_m:
                yield
                self.t1_s[k], self.t2_s[k], self.delay_s[k] = yield from self._best_model_stages(rk, yk)
            yield
        # The last axis's model is in place when the refit counts as done (the next stage).

    def _lags(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """For signals of n samples: the spectra (candidates, n + 1) of the candidate lags'
        impulse responses (1 − a)·aᵏ, k < n, a = exp(−step / T1), zero-padded to 2n; and
        the powers aᵏ⁺¹ (candidates, n)."""
        cached = self._lag_cache.get(n)
        if cached is None:
            a = np.exp(-_FIT_STEP_S / _T1_CANDIDATES_S)[:, None]
            powers = a ** np.arange(n + 1)[None, :]
            cached = np.fft.rfft((1.0 - a) * powers[:, :n], n=2 * n, axis=1), powers[:, 1:]
            # A full window's resampled length still alternates between neighbours (its
            # start moves against the fit's grid): keep a few lengths, not one.
            if len(self._lag_cache) >= 4:
                self._lag_cache.clear()
            self._lag_cache[n] = cached
        return cached

    def _best_model_stages(self, r: np.ndarray,
                           y: np.ndarray) -> Generator[None, None, tuple[float, float, float]]:
        """(T1, T2, transport delay) of the candidate model whose simulated response to r is nearest y, as
        the generator's return value; it yields between the stages (the filtering, each
        delay but the last).

        An output-error fit: the equation-error least squares (regressing on Δr and Δy)
        cannot tell T1 from T2 here, because r and y move almost together; simulating the
        candidates can. The model's response is y = ρ·r + (1 − ρ)·L(r), with L the
        first-order lag of time constant T1 (r held over each step, started at y's first
        value) and ρ = T2/T1; for each T1 of a grid and each transport delay tried, the best
        ρ is a least-squares fit in closed form.

        All candidate lags at once: L(r) is a causal convolution of r, computed by FFT for
        the whole grid (numpy's; scipy.signal's lfilter, one candidate at a time, cost
        270 calls per fit, and importing scipy.signal a second per process), plus the
        decaying start value aⁿ⁺¹·y₀. A delayed fit uses a prefix of the same convolution.
        """
        n = r.size
        spectra, powers = self._lags(n)
        filtered = np.fft.irfft(spectra * np.fft.rfft(r, n=2 * n)[None, :], n=2 * n, axis=1)[:, :n]
        yield
        best_cost, best = math.inf, (float(self.t1_s[0]), float(self.t2_s[0]), 0.0)
        # The response also has a transport delay (commands, filters), which the remaining-
        # lag estimate covers; fitted without it, T1 would stand in for it.
        for shift in range(_MAX_SHIFT + 1):
            m = n - shift
            rs, ys = r[:m], y[shift:]
            out = filtered[:, :m] + powers[:, :m] * ys[0]
            lagged = np.concatenate([np.full((out.shape[0], 1), ys[0]), out[:, :-1]], axis=1)
            u, v = rs[None, :] - lagged, ys[None, :] - lagged
            ratio = np.clip((u * v).sum(axis=1) / np.maximum((u * u).sum(axis=1), 1e-30),
                            0.0, _MAX_RATIO)
            costs = ((v - ratio[:, None] * u) ** 2).mean(axis=1)
            i = int(np.argmin(costs))
            if costs[i] < best_cost:
                best_cost = float(costs[i])
                best = (float(_T1_CANDIDATES_S[i]), float(ratio[i] * _T1_CANDIDATES_S[i]),
                        shift * _FIT_STEP_S)
            if shift < _MAX_SHIFT:
                yield
        first = min(best[0], self.max_s)
        return first, min(best[1], first), best[2]


#: Step of the response identification's resampled signals, s.
_FIT_STEP_S = 0.05
#: Transport delays tried by the identification, in fit steps (0 to 0.1 s).
_MAX_SHIFT = 2
#: Candidate time constants T1 of the identification, s, and the largest T2/T1.
_T1_CANDIDATES_S = np.arange(0.02, 0.601, 0.02)
_MAX_RATIO = 0.9
#: Tumour samples that may wait for the ticks to cover their time (see LoopGuard).
_GUARD_PENDING = 64
#: The response the guard models without a response inverse (none is identified then).
_FIXED_T1_S = np.full(3, RESPONSE_T1_S)
_FIXED_T2_S = np.full(3, RESPONSE_T2_S)


class LoopGuard:
    """How much of the prediction's correction to command: a weight per axis in [0, 1],
    chosen from the loops' outcomes, so that tracking is not worse than holding.

    The reference commanded is r = h + w·δ: h the hold loop's reference (minus the newest
    measured position) and δ the full loop's reference minus h. At each measured sample's
    time t the guard knows the tracking error its couch made, e = p + y (p the tumour, y
    the couch's measured offset from the baseline), and estimates the errors of the two
    loops it blends with G, the couch's identified response (the response inverse's model,
    delayed by its transport delay):

    - holding: e_h = p + G(h), the model simulated on the hold reference;
    - the full loop: e_f = e + G((1 − w)·δ), the measured error plus the part of the
      correction left out (measured outright while w is 1).

    With g = e_f − e_h, the weight minimizes the expected Σ(e_h + w·g)² per axis over a
    memory of ``memory_s``. The model is not the couch (friction, limits), and e_h rests
    on it: the residual R = Σ(y − G(r))², what the model missed of the couch's actual
    motion over the same memory, counts as that much more uncertain error in e_h, so

        w = (R − Σ e_h·g) / (Σ g² + R),  clipped to [0, 1]

    leans to the measured loop as far as the model is wrong. Holding is w = 0 and the
    full loop w = 1. The weight stays 1 for the first ``warmup_s`` of samples, while the
    response is identified. (Both hyper-parameters were chosen by leave-one-trace-out,
    ``bench/tracking_cv_guard.yaml``.)
    """

    def __init__(self, memory_s: float, warmup_s: float = 0.0, history_s: float = 3.0):
        if not (math.isfinite(memory_s) and memory_s > 0.0):
            raise SettingsError(f'guard memory {memory_s!r} s: a positive number expected')
        if not (math.isfinite(warmup_s) and warmup_s >= 0.0):
            raise SettingsError(f'guard warm-up {warmup_s!r} s: a number >= 0 expected')
        self.memory_s, self.warmup_s = float(memory_s), float(warmup_s)
        self.weight = np.ones(3)
        #: Per tick: the couch's measured offset y, and the model's responses G(h),
        #: G((1 − w)·δ) and G(r) (each (3,)).
        self._history = SampleWindow(history_s, 12)
        self._inputs = np.zeros((3, 3))  # the last tick's h, (1 − w)·δ and r
        self._lagged: np.ndarray | None = None  # the model's first-order lag of each
        self._delay_s = np.zeros(3)
        self._last_t = -math.inf
        self._pending: deque[tuple[float, np.ndarray]] = deque(maxlen=_GUARD_PENDING)
        self._cross = np.zeros(3)  # Σ e_h·g, m²
        self._energy = np.zeros(3)  # Σ g², m²
        self._residual = np.zeros(3)  # Σ (y − G(r))², m²
        self._first_s: float | None = None
        self._last_sample_s: float | None = None

    def reset(self) -> None:
        """A new baseline (the couch's offsets start again from it): forget the ticks and
        the model's state; the weight and the scores, which are about the patient's
        motion and the predictor, stay."""
        self._history.clear()
        self._lagged = None
        self._last_t = -math.inf
        self._pending.clear()

    def tick(self, now_s: float, held_m: np.ndarray, left_out_m: np.ndarray,
             commanded_m: np.ndarray, moved_m: np.ndarray, t1_s: np.ndarray, t2_s: np.ndarray,
             delay_s: np.ndarray | None = None) -> None:
        """One control tick at ``now_s``: the hold reference h, the part of the correction
        left out (1 − w)·δ, the reference commanded r and the couch's measured offset y
        (each (3,), from the baseline), and the response model per axis (T1, T2 and the
        transport delay, s). A tick not after the last one is ignored."""
        if delay_s is not None:
            self._delay_s = np.asarray(delay_s, dtype=float)
        inputs = np.stack([held_m, left_out_m, commanded_m])
        if self._lagged is None:
            self._lagged = inputs.copy()
        elif now_s <= self._last_t:
            return
        else:
            # The model's response (see ResponseInverse), its input held over the tick.
            a = np.exp(-(now_s - self._last_t) / np.maximum(t1_s, 1e-6))
            self._lagged = a * self._lagged + (1.0 - a) * self._inputs
        self._inputs = inputs
        ratio = np.where(t1_s > 1e-6, t2_s / np.maximum(t1_s, 1e-6), 1.0)
        response = ratio * inputs + (1.0 - ratio) * self._lagged
        self._last_t = float(now_s)
        self._history.append(self._last_t, moved_m, response[0], response[1], response[2])
        while self._pending and self._pending[0][0] <= self._last_t:
            self._outcome(*self._pending.popleft())

    def measurement(self, t_s: float, position_m: np.ndarray) -> None:
        """A tumour position (3,) true at ``t_s``, just arrived: scored against the ticks
        at that time, or once they cover it (at most the newest few wait)."""
        h = self._history
        if len(h) and t_s > h.newest_t:
            self._pending.append((float(t_s), np.asarray(position_m, dtype=float).copy()))
            return
        self._outcome(t_s, position_m)

    def _outcome(self, t_s: float, position_m: np.ndarray) -> None:
        h = self._history
        if (len(h) < 2 or not h.oldest_t <= t_s <= h.newest_t
                or (self._last_sample_s is not None and t_s <= self._last_sample_s)):
            return  # before the ticks kept, or not after the last sample scored
        t, v, delay = h.t, h.values, self._delay_s
        # y at the sample's time; the model's responses at that time less their delay.
        at = np.array([np.interp(t_s if k < 3 else t_s - delay[k % 3], t, v[:, k])
                       for k in range(12)])
        p = np.asarray(position_m, dtype=float)
        held = p + at[3:6]
        gap = p + at[0:3] + at[6:9] - held
        missed = at[0:3] - at[9:12]
        if self._first_s is None:
            self._first_s = t_s
        decay = (1.0 if self._last_sample_s is None
                 else math.exp(-(t_s - self._last_sample_s) / self.memory_s))
        self._last_sample_s = t_s
        self._cross = decay * self._cross + held * gap
        self._energy = decay * self._energy + gap * gap
        self._residual = decay * self._residual + missed * missed
        if t_s - self._first_s >= self.warmup_s:
            total = self._energy + self._residual
            safe = np.maximum(total, 1e-18)
            self.weight = np.where(total > 1e-18,
                                   np.clip((self._residual - self._cross) / safe, 0.0, 1.0), 1.0)


class TrackingController:
    """Table-top pose references against the tumour motion, in the selected directions."""

    def __init__(self, predictor: Predictor, directions: Sequence[str] = DEFAULT_DIRECTIONS,
                 lag_s: float = 0.2, estimate_lag: bool = True, baseline: np.ndarray | None = None,
                 stale_after_s: float = 1.0, lead_fraction: float = LEAD_FRACTION,
                 compensation: ResponseInverse | None = None,
                 max_lag_s: float = MAX_LAG_S, guard: LoopGuard | None = None):
        if not (math.isfinite(lead_fraction) and 0.0 <= lead_fraction <= 1.5):
            raise SettingsError(f'lead fraction {lead_fraction!r} outside [0, 1.5]')
        self.lead_fraction = float(lead_fraction)
        self.predictor = predictor
        self.axes = direction_axes(directions)
        self.directions = tuple(directions)
        self.lag = LagEstimator(lag_s, max_lag_s=max_lag_s) if estimate_lag else None
        self.fixed_lag_s = float(lag_s)
        self.baseline = np.eye(4) if baseline is None else np.array(baseline, dtype=float)
        self.stale_after_s = stale_after_s
        self.last_measurement_s: float | None = None
        self.last_position_m = np.zeros(3)
        self._mask = np.zeros(3)  # −1 on the tracked axes
        self._mask[list(self.axes)] = -1.0
        #: With a response inverse the lag is what remains after it (the desired offset
        #: against the measured one), and the forecast covers only that and the latency.
        self.compensation = compensation
        self._desired_m = np.zeros(3)
        self._measured_since_tick = False  # see reference()
        self._tick_measured = False  # whether the last reference's tick brought one
        self.guard = guard
        self._delta_m = np.zeros(3)
        self._held_m = np.zeros(3)

    @property
    def lag_s(self) -> float:
        """The response lag the forecast covers, s."""
        return self.lag.estimate_s if self.lag is not None else self.fixed_lag_s

    def set_baseline(self, table_top2room: np.ndarray) -> None:
        """The pose the tracking moves about (where the setup correction left the couch)."""
        self.baseline = np.array(table_top2room, dtype=float)
        if self.compensation is not None:
            self.compensation.reset()
        if self.guard is not None:
            self.guard.reset()

    def measurement(self, t_s: float, position_m: np.ndarray) -> None:
        """A tumour displacement true at ``t_s`` (its stamp)."""
        self.predictor.update(t_s, position_m)
        self._measured_since_tick = True
        self.last_measurement_s = float(t_s)
        self.last_position_m = np.asarray(position_m, dtype=float).reshape(3).copy()
        if self.guard is not None:
            # The tracked axes only (−mask is 1 there): the others' error is not the loop's.
            self.guard.measurement(float(t_s), self.last_position_m * -self._mask)

    def is_stale(self, now_s: float) -> bool:
        """True when no measurement is younger than ``stale_after_s``."""
        return self.last_measurement_s is None or now_s - self.last_measurement_s > self.stale_after_s

    def _tracked(self, forecast: np.ndarray) -> np.ndarray:
        """Minus the forecast on the tracked axes, zero on the others."""
        offset: np.ndarray = self._mask * forecast
        return offset

    def desired_offset_m(self, now_s: float) -> np.ndarray:
        """Where the table top should be now, from the baseline (3,): minus the forecast."""
        return self._tracked(self.predictor.predict(now_s + self.lead_fraction * self.lag_s))

    def offset_m(self, now_s: float) -> np.ndarray:
        """The table-top translation from the baseline to command at ``now_s`` (3,)."""
        full = self._full_offset_m(now_s)
        if self.guard is None:
            return full
        held = self._tracked(self.last_position_m)
        self._held_m = held
        self._delta_m = full - held
        return held + self.guard.weight * self._delta_m

    def _full_offset_m(self, now_s: float) -> np.ndarray:
        ahead = now_s + self.lead_fraction * self.lag_s
        desired = self._tracked(self.predictor.predict(ahead))
        self._desired_m = desired
        if self.compensation is None:
            return desired
        # The forecast's own rate at that time (a central difference on the forecast, not
        # on successive forecasts, which jump with each new measurement).
        step = _RATE_STEP_S
        rate = (self._tracked(self.predictor.predict(ahead + step))
                - self._tracked(self.predictor.predict(ahead - step))) / (2.0 * step)
        return self.compensation.reference(now_s, desired, rate)

    def reference(self, now_s: float) -> np.ndarray:
        """The table-top pose reference (4, 4) at ``now_s``.

        A tick that brought no measurement first lets the predictor do the work its last
        update left due (a refit: see Predictor.maintain), so the two costs fall on
        different ticks.
        """
        self._tick_measured, self._measured_since_tick = self._measured_since_tick, False
        if not self._tick_measured:
            self.predictor.maintain()
        pose = self.baseline.copy()
        pose[:3, 3] += self.offset_m(now_s)
        return pose

    def observe(self, now_s: float, reference: np.ndarray, measured: np.ndarray) -> None:
        """Feed the lag estimator (and the response identification) with the commanded and
        the measured pose (4, 4) at now_s."""
        commanded = reference[:3, 3] - self.baseline[:3, 3]
        moved = measured[:3, 3] - self.baseline[:3, 3]
        if self.compensation is not None:
            self.compensation.observe(now_s, commanded, moved, spare=not self._tick_measured)
        if self.lag is not None:
            self.lag.observe(now_s, self._desired_m if self.compensation is not None else commanded,
                             moved, spare=not self._tick_measured)
        if self.guard is not None:
            c = self.compensation
            t1 = c.t1_s if c is not None else _FIXED_T1_S
            t2 = c.t2_s if c is not None else _FIXED_T2_S
            self.guard.tick(now_s, self._held_m, (1.0 - self.guard.weight) * self._delta_m,
                            commanded, moved, t1, t2,
                            c.delay_s if c is not None else None)

    def tracking_error_m(self, tumour_m: np.ndarray, measured: np.ndarray) -> np.ndarray:
        """The tumour relative to the beam (3,): its displacement plus the couch's."""
        reference: np.ndarray = np.asarray(tumour_m, dtype=float) + (measured[:3, 3] - self.baseline[:3, 3])
        return reference


@dataclass(frozen=True)
class TrackingOptions:
    """Everything that makes a tracking controller: the node's parameters and the offline
    evaluator's settings both become these.

    ``predict`` False is the loop without prediction: the newest measured position, no
    lag estimate and no response inverse. ``lag_s`` and ``lead_fraction`` default to the
    values for the loop with or without the response inverse; ``max_lag_s`` is the largest
    lag estimate. ``guard_memory_s`` and ``guard_warmup_s`` are the :class:`LoopGuard`'s
    (a memory of 0: no guard).
    """

    predict: bool = True
    predictor: str = DEFAULT_PREDICTOR
    predictor_options: Mapping[str, Any] = field(default_factory=dict)
    directions: tuple[str, ...] = DEFAULT_DIRECTIONS
    compensate: bool = True
    response_t1_s: float = RESPONSE_T1_S
    response_t2_s: float = RESPONSE_T2_S
    identify_response: bool = True
    lag_s: float | None = None
    lead_fraction: float | None = None
    max_lag_s: float = MAX_LAG_S
    estimate_lag: bool = True
    guard_memory_s: float = GUARD_MEMORY_S
    guard_warmup_s: float = GUARD_WARMUP_S
    stale_after_s: float = 1.0

    @property
    def compensating(self) -> bool:
        return self.predict and self.compensate

    def initial_lag_s(self) -> float:
        if self.lag_s is not None:
            return self.lag_s
        return RESIDUAL_LAG_S if self.compensating else UNCOMPENSATED_LAG_S

    def lead(self) -> float:
        if self.lead_fraction is not None:
            return self.lead_fraction
        return RESIDUAL_LEAD_FRACTION if self.compensating else LEAD_FRACTION


def make_tracking(options: TrackingOptions, model: Predictor | None = None) -> TrackingController:
    """The tracking controller of ``options`` (with ``model`` as its predictor, if given).

    Raises:
        SettingsError: an unknown predictor or option, a direction, a lag or lead out of
            range.
    """
    o = options
    if model is not None:
        predictor = model
    else:
        predictor = (make_predictor(o.predictor, **dict(o.predictor_options)) if o.predict
                     else make_predictor('none'))
    compensation = (ResponseInverse(o.response_t1_s, o.response_t2_s, identify=o.identify_response)
                    if o.compensating else None)
    return TrackingController(predictor, o.directions, lag_s=o.initial_lag_s(),
                              estimate_lag=o.estimate_lag and o.predict,
                              stale_after_s=o.stale_after_s, lead_fraction=o.lead(),
                              compensation=compensation, max_lag_s=o.max_lag_s,
                              guard=_make_guard(o))


def _make_guard(o: TrackingOptions) -> LoopGuard | None:
    if not (math.isfinite(o.guard_memory_s) and o.guard_memory_s >= 0.0):
        raise SettingsError(f'guard memory {o.guard_memory_s!r} s: a number >= 0 expected '
                            f'(0: no guard)')
    if not o.predict or o.guard_memory_s == 0.0:
        return None
    return LoopGuard(o.guard_memory_s, o.guard_warmup_s)
