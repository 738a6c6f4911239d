"""Safe motion: time-optimal joint moves, keep-out zones and the motion state machine.

After the interlocks of Flanz et al. (Table 4 of the PPS paper: motion only with an enable
held, permissive zones with reduced speed near obstacles, stop and emergency stop, watchdogs)
and shared by setup correction and tumour tracking:

- :class:`JointMove`: a straight line in joint space from rest to rest, every joint on one
  trapezoidal (or triangular) time profile, as fast as the slowest joint allows within its
  speed and acceleration limits; its duration is the predicted move time.
- :class:`KeepOutZone` / :class:`ZoneGuard`: boxes in ``iec_fixed`` that protected points of
  the table top (in ``table_top`` coordinates) must not enter, each with a buffer around it in
  which the speed is limited. A move whose path enters a box is refused before it starts.
- :class:`Supervisor`: who may move, and what must happen when something goes wrong. States:
  ``disabled`` (no enable held), ``idle`` (enabled, holding), ``moving`` (a correction),
  ``tracking``, ``stopped`` (a soft stop: cleared by releasing and pressing enable again;
  a reset leaves it for ``disabled``), ``fault`` (a watchdog tripped: soft stop, cleared by
  reset once the cause is gone), ``estop`` (latched until reset). Every transition is
  recorded with its reason, and the drive actions the node must carry out
  (:class:`DriveAction`: ``stop``, ``estop``, ``reset`` of the plant or bridge) are queued.

No restart without a new press (IEC 60204-1, IEC 60601-2-1: motion stopped does not start
again without a new deliberate action). A *press* is a ``true`` on the enable after a
``false`` (the release), or the first ``true`` since the start. Every ``true`` after a press
is a *refresh* of the same hold until the ``false``. A hold that is not refreshed within
``enable_timeout_s`` has *lapsed* (a lost link, a stopped client): that is no release.
While motion may be commanded it soft-stops, as a release does; in any state, from then on
every ``true`` is refused with the reason, and neither refreshes the hold nor ends the
lapse, until a ``false`` arrives; the ``true`` after that ``false`` is a press. So the
refreshes of a pendant held through a cut link, arriving when the link returns, do not
start the couch again. The watchdog tick finds a lapse, at the time it is handed (the
executor hands it the last punctual tick's for a while after a hold-up of the node), so
that refreshes still queued behind a hold-up do not make a lapse. A hold on at a stopping
event (a stop, an e-stop, a fault: the operator's, the drive's own, a watchdog's, a lost couch
state), or begun while an e-stop or fault was latched, never enables motion: its refreshes are
refused with the reason (they keep the hold going), after a reset too, until it is released
and the enable pressed again. A reset itself never enables.

Pure code, no ROS; times are arguments.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.signal import lfilter

from couch_controller.errors import MotionRefused as MotionRefused  # where it was defined
from couch_controller.errors import SettingsError
from couch_interfaces.estop import DEFAULT_HOLD_S, EstopLatch
from couch_interfaces.statuses import MotionState as MotionState  # its names are the contract's

# ---------------------------------------------------------------- joint moves


@dataclass(frozen=True)
class JointMove:
    """A synchronized time-optimal move ``start → goal`` beginning at ``t0_s``.

    The joints follow q(t) = start + s(t)·(goal − start) with s rising from 0 to 1 on a
    trapezoidal profile whose speed and acceleration are the largest every joint can take:
    ṡ ≤ min(v_i/|d_i|), s̈ ≤ min(a_i/|d_i|).
    """

    start: np.ndarray
    goal: np.ndarray
    speed_limit: np.ndarray
    accel_limit: np.ndarray
    t0_s: float = 0.0
    speed_scale: float = 1.0  # < 1 inside a keep-out zone's buffer
    _profile: tuple[float, float, float, float] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ('start', 'goal', 'speed_limit', 'accel_limit'):
            value = np.asarray(getattr(self, name), dtype=float).reshape(-1)
            if not np.all(np.isfinite(value)):
                raise SettingsError(f'move {name} has non-finite entries: {value}')
            object.__setattr__(self, name, value)
        if np.any(self.speed_limit <= 0.0) or np.any(self.accel_limit <= 0.0):
            raise SettingsError('speed and acceleration limits must be positive')
        if not 0.0 < self.speed_scale <= 1.0:
            raise SettingsError(f'speed scale must be in (0, 1], got {self.speed_scale}')
        distance = np.abs(self.goal - self.start)
        moving = distance > 0.0
        if not np.any(moving):
            object.__setattr__(self, '_profile', (1.0, 1.0, 0.0, 0.0))
            return
        v = float(np.min(self.speed_limit[moving] / distance[moving])) * self.speed_scale
        a = float(np.min(self.accel_limit[moving] / distance[moving]))
        if v * v / a >= 1.0:  # triangular: the speed limit is never reached
            v = math.sqrt(a)
            ramp = v / a
            cruise = 0.0
        else:
            ramp = v / a
            cruise = 1.0 / v - ramp
        object.__setattr__(self, '_profile', (v, a, ramp, cruise))

    @property
    def duration_s(self) -> float:
        """The move time, s (0 for no move)."""
        _, _, ramp, cruise = self._profile
        return 2.0 * ramp + cruise

    def fraction(self, t_s: float) -> float:
        """s(t): 0 before the start, 1 from the end on."""
        v, a, ramp, cruise = self._profile
        tau = t_s - self.t0_s
        if tau <= 0.0:
            return 0.0
        if tau >= 2.0 * ramp + cruise:
            return 1.0
        if tau < ramp:
            return 0.5 * a * tau * tau
        if tau < ramp + cruise:
            return 0.5 * a * ramp * ramp + v * (tau - ramp)
        rest = 2.0 * ramp + cruise - tau
        return 1.0 - 0.5 * a * rest * rest

    def fractions(self, t_s: np.ndarray) -> np.ndarray:
        """``fraction`` at each of the times ``t_s`` (an array)."""
        v, a, ramp, cruise = self._profile
        tau = np.asarray(t_s, dtype=float) - self.t0_s
        rest = 2.0 * ramp + cruise - tau
        out: np.ndarray = np.select(
            [tau <= 0.0, tau >= 2.0 * ramp + cruise, tau < ramp, tau < ramp + cruise],
            [0.0, 1.0, 0.5 * a * tau * tau, 0.5 * a * ramp * ramp + v * (tau - ramp)],
            1.0 - 0.5 * a * rest * rest)
        return out

    def position(self, t_s: float) -> np.ndarray:
        """Joint positions at ``t_s``."""
        out: np.ndarray = self.start + self.fraction(t_s) * (self.goal - self.start)
        return out

    def done(self, t_s: float) -> bool:
        return t_s >= self.t0_s + self.duration_s

    def following_error(self, t_s: float, position: np.ndarray, lag_s: float = 0.0,
                        limit: np.ndarray | None = None, samples: int = 13) -> np.ndarray:
        """Commanded − measured joint positions at ``t_s``, letting the couch run late.

        Of the plan's positions at ``t_s − τ`` for ``samples`` values of τ in ``[0, lag_s]``,
        the one closest to ``position`` counts (closest: the smallest largest deviation in
        units of ``limit``, per joint, default 1). A couch that follows the path up to
        ``lag_s`` behind the plan (its goal reached it late, as on a busy machine) is not in
        error; one off the path, stuck, or ahead of the plan is.

        Args:
            t_s: the time of the measurement, s.
            position: shape (n,), the measured joints, m or rad.
            lag_s: how far behind the plan the couch may run, s (>= 0).
            limit: shape (n,), the following-error limits, to compare joints of mixed units.
            samples: values of τ tried (the error from their spacing is at most speed ×
                ``lag_s`` / (2 (samples − 1))).

        Returns:
            Shape (n,): commanded − measured, m or rad.
        """
        measured = np.asarray(position, dtype=float)
        scale = np.ones_like(measured) if limit is None else np.asarray(limit, dtype=float)
        best: np.ndarray = self.position(t_s) - measured
        if lag_s <= 0.0:
            return best
        best_norm = float(np.max(np.abs(best) / scale))
        for tau in np.linspace(0.0, lag_s, samples)[1:]:
            error = self.position(t_s - float(tau)) - measured
            norm = float(np.max(np.abs(error) / scale))
            if norm < best_norm:
                best, best_norm = error, norm
        return best

    def response_s(self, time_constant_s: float, fraction: float, step_s: float = 1e-3) -> float:
        """When a couch whose joints follow this move with a first-order lag is there, s
        after ``t0_s``.

        The couch's position loops follow the planned profile s(t) as y' = (s − y)/τ; the
        move counts as there once 1 − y ≤ ``fraction`` (the tolerance as a share of the
        motion). τ = 0 (drives that follow their trajectory closely) gives
        ``duration_s``. During the profile y is stepped exactly for s held over each
        ``step_s``; after it, 1 − y decays as exp(−t/τ), solved in closed form.

        Raises:
            SettingsError: a negative or non-finite τ, a fraction outside (0, 1], or a
                step that is not positive.
        """
        if not (math.isfinite(time_constant_s) and time_constant_s >= 0.0):
            raise SettingsError(f'response time constant must be finite and >= 0 s, got '
                                f'{time_constant_s!r}')
        if not 0.0 < fraction <= 1.0:
            raise SettingsError(f'response fraction must be in (0, 1], got {fraction!r}')
        if not step_s > 0.0:
            raise SettingsError(f'response step must be > 0 s, got {step_s!r}')
        duration = self.duration_s
        if time_constant_s == 0.0 or duration == 0.0:
            return duration
        decay = math.exp(-step_s / time_constant_s)
        steps = int(math.ceil(duration / step_s))
        s = self.fractions(self.t0_s + (np.arange(steps) + 0.5) * step_s)
        # y_k = decay·y_(k-1) + (1 − decay)·s_k, y_(-1) = 0: the lag stepped exactly for s
        # held over each step, as one filter over the whole profile (planned on the
        # request's path: a Python loop per millisecond cost milliseconds per request).
        y = lfilter([1.0 - decay], [1.0, -decay], s)
        there = np.flatnonzero((1.0 - y <= fraction) & (s >= 1.0))
        if there.size:
            return float(there[0] + 1) * step_s
        left = 1.0 - float(y[-1])
        if left <= fraction:
            return steps * step_s
        return steps * step_s + time_constant_s * math.log(left / fraction)

    def path(self, samples: int) -> np.ndarray:
        """``samples`` joint vectors evenly spaced along the path (both ends included)."""
        s = np.linspace(0.0, 1.0, max(samples, 2))
        out: np.ndarray = self.start[None, :] + s[:, None] * (self.goal - self.start)[None, :]
        return out


# ---------------------------------------------------------------- keep-out zones


@dataclass(frozen=True)
class KeepOutZone:
    """An axis-aligned box in ``iec_fixed`` (m) and the buffer around it."""

    name: str
    low_m: np.ndarray
    high_m: np.ndarray
    buffer_m: float = 0.05

    def __post_init__(self) -> None:
        low = np.asarray(self.low_m, dtype=float).reshape(3)
        high = np.asarray(self.high_m, dtype=float).reshape(3)
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(low < high)):
            raise SettingsError(f'keep-out zone {self.name!r}: need finite low < high, got '
                             f'{low} and {high}')
        if not (math.isfinite(self.buffer_m) and self.buffer_m >= 0.0):
            raise SettingsError(f'keep-out zone {self.name!r}: buffer must be >= 0 m')
        object.__setattr__(self, 'low_m', low)
        object.__setattr__(self, 'high_m', high)

    def distance_m(self, points: np.ndarray) -> np.ndarray:
        """Distance of each point (k, 3) from the box (0 inside)."""
        gap = np.maximum(np.maximum(self.low_m - points, points - self.high_m), 0.0)
        out: np.ndarray = np.sqrt((gap**2).sum(axis=1))
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> KeepOutZone:
        """From ``{name, low_m: [x, y, z], high_m: [x, y, z], buffer_m}``."""
        try:
            return cls(str(data['name']), np.asarray(data['low_m'], dtype=float),
                       np.asarray(data['high_m'], dtype=float), float(data.get('buffer_m', 0.05)))
        except (KeyError, TypeError, ValueError) as err:
            raise SettingsError(f'keep-out zone {data!r}: {err}') from err


#: Points of the table top guarded against keep-out zones, table_top coordinates (m): the
#: corners of a 0.53 m × 2.1 m top whose surface is 0.15 m below the isocentre and whose
#: gantry end reaches 0.6 m past it (a typical patient set-up).
DEFAULT_GUARDED_POINTS_M = np.array([
    [-0.265, 0.6, -0.15], [0.265, 0.6, -0.15], [-0.265, -1.5, -0.15], [0.265, -1.5, -0.15],
    [0.0, 0.6, -0.15], [0.0, -1.5, -0.15],
])


@dataclass(frozen=True)
class ZoneViolation:
    """The first place a path enters a keep-out zone."""

    zone: str
    fraction: float  # along the path, 0..1
    point_m: np.ndarray  # the guarded point, in iec_fixed

    def __str__(self) -> str:
        p = ', '.join(f'{1e3 * v:.0f}' for v in self.point_m)
        return (f'path enters keep-out zone {self.zone!r} at {100 * self.fraction:.0f} % of the '
                f'move (table-top point at [{p}] mm)')


class ZoneGuard:
    """Checks poses and paths of the table top against keep-out zones."""

    def __init__(self, zones: Sequence[KeepOutZone] = (),
                 points_m: npt.ArrayLike = DEFAULT_GUARDED_POINTS_M,
                 buffer_speed_scale: float = 0.25, samples_per_m: float = 500.0):
        self.zones = tuple(zones)
        self.points_m = np.asarray(points_m, dtype=float).reshape(-1, 3)
        self.buffer_speed_scale = buffer_speed_scale
        self.samples_per_m = samples_per_m

    def _room_points(self, pose: np.ndarray) -> np.ndarray:
        out: np.ndarray = self.points_m @ pose[:3, :3].T + pose[:3, 3]
        return out

    def check_pose(self, pose: np.ndarray) -> tuple[str | None, bool]:
        """(zone entered or None, whether a buffer is entered) for one table-top pose."""
        points = self._room_points(pose)
        in_buffer = False
        for zone in self.zones:
            d = zone.distance_m(points)
            if np.any(d <= 0.0):
                return zone.name, True
            in_buffer |= bool(np.any(d <= zone.buffer_m))
        return None, in_buffer

    def check_path(self, poses_along: Callable[[int], np.ndarray],
                   length_m: float) -> tuple[ZoneViolation | None, bool]:
        """Check the table-top poses (n, 4, 4) that ``poses_along(n)`` returns along a path
        whose guarded points travel at most ``length_m``; sampled every 2 mm or finer."""
        if not self.zones:
            return None, False
        samples = max(int(math.ceil(length_m * self.samples_per_m)) + 1, 2)
        poses = poses_along(samples)
        in_buffer = False
        for k, pose in enumerate(poses):
            points = self._room_points(pose)
            for zone in self.zones:
                d = zone.distance_m(points)
                inside = np.flatnonzero(d <= 0.0)
                if inside.size:
                    return ZoneViolation(zone.name, k / (len(poses) - 1), points[inside[0]]), True
                in_buffer |= bool(np.any(d <= zone.buffer_m))
        return None, in_buffer

    def travel_m(self, start_pose: np.ndarray, goal_pose: np.ndarray) -> float:
        """Largest straight-line distance a guarded point covers between two poses."""
        return float(np.max(np.linalg.norm(self._room_points(goal_pose)
                                           - self._room_points(start_pose), axis=1)))


# ---------------------------------------------------------------- the state machine


class DriveAction(enum.StrEnum):
    """What the drive (the plant node, the serial bridge) is asked to do, one service each
    (``/couch/drive/<action>``)."""

    STOP = 'stop'  # decelerate at the acceleration limit and hold
    ESTOP = 'estop'  # brake at once, latched until reset
    RESET = 'reset'  # leave a stop, e-stop or fault: follow setpoints again


#: States in which motion may be commanded.
ACTIVE = (MotionState.IDLE, MotionState.MOVING, MotionState.TRACKING)
#: How the refusal of a true after a lapse of the enable begins.
ENABLE_LAPSED = 'the enable lapsed'


@dataclass(frozen=True)
class Transition:
    t_s: float
    old: MotionState
    new: MotionState
    reason: str


@dataclass(frozen=True)
class SupervisorSettings:
    enable_timeout_s: float = 0.5  # hold-to-run: the enable must be refreshed this often
    # Couch state older than this faults. The couch streams its state at 100-250 Hz, so this
    # is 50-125 missed states; 0.25 s faulted a healthy couch whenever the console PC was
    # busy for a moment (a process starting, a compile), which a hospital's PC will be.
    state_timeout_s: float = 0.5
    following_error: tuple[float, ...] = (0.01,) * 6  # m or rad per joint; beyond it faults
    # A reset sooner than this after an e-stop is refused, as a released-button check would:
    # a reset racing an e-stop (two operators, a script) must not release the brakes.
    estop_reset_hold_s: float = DEFAULT_HOLD_S


class Supervisor:
    """The motion state machine; see the module docstring."""

    def __init__(self, settings: SupervisorSettings = SupervisorSettings()):
        self.settings = settings
        self.state = MotionState.DISABLED
        self.reason = 'not enabled yet'
        self.enabled_until_s = -math.inf  # motion stays enabled until then without a refresh
        # The hold of the enable: on from a true (taken or refused) until a false, or until a
        # tick finds it not refreshed by held_until_s (a lapse). A true while it is off and
        # no lapse stands is a press.
        self.enable_held = False
        self.held_until_s = -math.inf
        # Why every true is refused since the hold lapsed; None when it did not. Cleared
        # only by a false: a lapse is no release.
        self.lapsed: str | None = None
        # Why the present hold may not enable motion (it was on at a stopping event, or
        # began while an e-stop or fault was latched); None when it may. Cleared only when
        # the hold ends.
        self.held_across: str | None = None
        self.transitions: deque[Transition] = deque(maxlen=1000)
        self.drive_actions: deque[DriveAction] = deque()
        self._fault_cause: str | None = None
        # Corrections begun since the enable was last pressed: one per press, as the
        # motion-enable and move buttons of clinical couches require.
        self.corrections_this_press = 0
        self.latch = EstopLatch(settings.estop_reset_hold_s)

    # -- helpers
    def _go(self, now_s: float, new: MotionState, reason: str) -> None:
        if new is self.state and reason == self.reason:
            return
        self.transitions.append(Transition(now_s, self.state, new, reason))
        self.state, self.reason = new, reason

    def _soft_stop(self, now_s: float, new: MotionState, reason: str) -> None:
        if self.state in (MotionState.MOVING, MotionState.TRACKING, MotionState.IDLE):
            self.drive_actions.append(DriveAction.STOP)
        self._go(now_s, new, reason)

    def _release(self) -> None:
        """The enable was released (a false): the next true is a press."""
        self.enable_held = False
        self.held_across = None
        self.lapsed = None

    def _lapse(self) -> None:
        """The hold was not refreshed within the timeout: it ended, but it was no release;
        every true is refused until a false."""
        self.enable_held = False
        self.held_across = None  # the lapse refuses the trues now, until the same false
        self.lapsed = (f'{ENABLE_LAPSED} (not refreshed within '
                       f'{self.settings.enable_timeout_s:g} s: a lost link or a stopped '
                       'client); release it and press it again')

    def _stopping_event(self, event: str) -> None:
        """A stop, e-stop or fault: a hold on now may not start motion again."""
        if self.enable_held and self.held_across is None:
            self.held_across = (f'the enable has been held since before the {event}: '
                                'release it and press it again')

    def _pressed_during(self, event: str) -> None:
        """A true refused while ``event`` is latched: its hold may not start motion once
        reset (a reset must not start the couch)."""
        if self.held_across is None:
            self.held_across = (f'the enable was pressed during the {event} and held since: '
                                'release it and press it again')

    @property
    def may_move(self) -> bool:
        return self.state in ACTIVE

    # -- operator inputs
    def enable(self, now_s: float, on: bool, state_ok: bool = True) -> tuple[bool, str]:
        """The hold-to-run input (/couch/enable). Returns (success, message).

        ``state_ok``: whether couch state is arriving; without it motion cannot be enabled.
        A false is the release: it ends the hold and a lapse, and the next true is a press.
        After a lapse (a hold a tick found not refreshed within the timeout) every true is
        refused with the reason, and leaves the lapse as it is, until a false. Otherwise a
        true refreshes the hold whether it is taken or refused (see the module docstring: a
        hold that was on at a stopping event is refused until released and pressed again).
        """
        if not on:
            self._release()
            if self.state in ACTIVE:
                self._soft_stop(now_s, MotionState.DISABLED, 'enable released')
            elif self.state is MotionState.STOPPED:
                self._go(now_s, MotionState.DISABLED, 'enable released after a stop')
            return True, f'motion disabled ({self.state.value})'
        if self.lapsed is not None:
            return False, self.lapsed  # no press, no refresh: the lapse stands
        self.enable_held = True
        self.held_until_s = now_s + self.settings.enable_timeout_s
        again = 'then release the enable and press it again'
        if self.state is MotionState.ESTOP:
            self._pressed_during('e-stop')
            return False, f'e-stop latched: reset first, {again}'
        if self.state is MotionState.FAULT:
            self._pressed_during('fault')
            return False, f'fault: {self.reason}; reset first, {again}'
        if self.held_across is not None:
            return False, self.held_across
        if not state_ok and self.state not in ACTIVE:
            return False, 'no couch state arriving: cannot enable'
        self.enabled_until_s = self.held_until_s
        if self.state in (MotionState.DISABLED, MotionState.STOPPED):
            # A press (a hold on at the stop was refused above): the drive runs again.
            self.drive_actions.append(DriveAction.RESET)
            self.corrections_this_press = 0
            self._go(now_s, MotionState.IDLE, 'enabled')
        return True, f'enabled until {self.enabled_until_s:.3f} s ({self.state.value})'

    def stop(self, now_s: float, reason: str = 'stop requested') -> tuple[bool, str]:
        """Soft stop (/couch/stop): decelerate at the acceleration limit and hold."""
        self._stopping_event('stop')
        if self.state is MotionState.ESTOP:
            return True, 'e-stop already latched'
        if self.state in ACTIVE:
            self._soft_stop(now_s, MotionState.STOPPED, reason)
        else:
            self.drive_actions.append(DriveAction.STOP)
        return True, f'stopped ({self.state.value})'

    def estop(self, now_s: float, reason: str = 'e-stop requested') -> tuple[bool, str]:
        """Emergency stop (/couch/estop): stop commanding at once, latched until reset."""
        self._stopping_event('e-stop')
        self.drive_actions.append(DriveAction.ESTOP)
        self.latch.estop(now_s)
        self._go(now_s, MotionState.ESTOP, reason)
        return True, 'e-stop latched until reset'

    def reset(self, now_s: float, state_ok: bool = True) -> tuple[bool, str]:
        """Reset (/couch/reset): leave e-stop, fault or stop for ``disabled``.

        It never enables motion: an enable held since before the stop, e-stop or fault (or
        pressed while it was latched) stays refused until released and pressed again.
        """
        if self.state is MotionState.FAULT and self._fault_cause and not state_ok:
            return False, f'cannot reset: {self._fault_cause} persists'
        if self.state is MotionState.ESTOP:
            released, why = self.latch.reset(now_s)
            if not released:
                return False, f'cannot reset: {why}'
        if self.state in (MotionState.ESTOP, MotionState.FAULT, MotionState.STOPPED):
            self.drive_actions.append(DriveAction.RESET)
            self._fault_cause = None
            self._go(now_s, MotionState.DISABLED, 'reset')
            if self.held_across is not None or self.lapsed is not None:
                return True, ('reset: motion disabled until the enable is released and '
                              'pressed again')
            return True, 'reset: motion disabled until enabled'
        return True, f'nothing to reset ({self.state.value})'

    # -- motion
    def begin(self, now_s: float, mode: MotionState) -> None:
        """Start a correction (MOVING) or tracking (TRACKING); raises MotionRefused."""
        if mode not in (MotionState.MOVING, MotionState.TRACKING):
            raise SettingsError(f'not a motion mode: {mode}')
        if not self.may_move:
            raise MotionRefused(f'motion not allowed: couch {self.state.value} ({self.reason})')
        if self.state is not MotionState.IDLE and self.state is not mode:
            raise MotionRefused(f'couch busy: {self.state.value}')
        if mode is MotionState.MOVING:
            if self.corrections_this_press >= 1:
                raise MotionRefused('one correction per press of the enable: release it and '
                                    'press it again for the next')
            self.corrections_this_press += 1
        self._go(now_s, mode, 'correction started' if mode is MotionState.MOVING
                 else 'tracking started')

    def end(self, now_s: float, mode: MotionState, reason: str) -> None:
        """A correction settled or tracking ended: back to IDLE."""
        if self.state is mode:
            self._go(now_s, MotionState.IDLE, reason)

    def fault(self, now_s: float, cause: str) -> None:
        """A fault found outside the supervisor (for example a refused reference)."""
        if self.state in (MotionState.ESTOP, MotionState.FAULT):
            return
        self._stopping_event('fault')
        self._fault_cause = cause
        self._soft_stop(now_s, MotionState.FAULT, cause)

    # -- watchdogs
    def tick(self, now_s: float, state_age_s: float | None,
             following_error: np.ndarray | None = None) -> None:
        """Check the watchdogs at ``now_s``.

        ``state_age_s``: age of the newest couch state (None: never received);
        ``following_error``: |commanded − measured| per joint while a correction runs.
        An enable not refreshed by now has lapsed, in any state: motion soft-stops, and
        every true is refused until a false (no true after a lapse is a press).
        """
        if self.state in ACTIVE and now_s > self.enabled_until_s:
            self._lapse()
            self._soft_stop(now_s, MotionState.DISABLED,
                            f'enable not refreshed within {self.settings.enable_timeout_s:g} s')
        if self.enable_held and now_s > self.held_until_s:
            self._lapse()
        if self.state in ACTIVE:
            if state_age_s is None or state_age_s > self.settings.state_timeout_s:
                age = 'never received' if state_age_s is None else f'{state_age_s:.2f} s old'
                self.fault(now_s, f'couch state not arriving ({age}, timeout '
                                  f'{self.settings.state_timeout_s:g} s)')
                return
        if self.state is MotionState.MOVING and following_error is not None:
            limit = np.asarray(self.settings.following_error, dtype=float)
            over = np.flatnonzero(np.abs(following_error) > limit)
            if over.size:
                j = int(over[0])
                self.fault(now_s, f'following error of joint {j + 1}: '
                                  f'{abs(float(following_error[j])):.4g} > {limit[j]:.4g}')
