"""Tumour positions are checked like every other input before they may move the couch.

A tumour position comes from an imaging system (KIM, an external-marker surrogate, a
replayed trace) as a displacement from the planned position, stamped when it was true. A
broken or hostile source can send a stamp from the future (which would hold off the stale
watchdog and every later sample), an old one, the same sample again, or a displacement no
patient produces. :class:`TumourGate` accepts a sample only when

- its stamp is at most ``max_age_s`` old and at most ``max_future_s`` ahead of the
  controller's clock, and after the last accepted one (a repeated or out-of-order sample is
  refused);
- the displacement is within ``max_displacement_m`` of the planned position (Euclidean):
  liver and lung tumours move up to a few centimetres (Seppenwoolde et al. 2002 measured
  lung tumour amplitudes up to 24.6 mm; the shared KIM liver and external-marker traces
  reach 27 mm), so the default 40 mm passes every real trace and refuses a gross error;
- it is reachable from the recent accepted samples at a physiological speed: for each
  accepted sample of the last ``speed_window_s``, ``|Δp| ≤ noise_m + max_speed_m_s · Δt``.
  Tumour speeds stay below a few hundred mm/s (the shared traces reach 87 mm/s); the noise
  allowance covers the imaging noise, and comparing with the whole window (not only the
  last sample) keeps a fast burst of small steps from walking the tumour away.

The table-top reference built from accepted samples is checked too (:meth:`check_offset`):
its offset from the tracking baseline stays within ``max_excursion_m``. The node checks
the model's joint limits on top.

Every refusal is counted by kind (:class:`RefusalCounts`), for the node's once-a-second
diagnostics summary. ``consecutive`` counts refusals since the last accepted sample: after
``max_consecutive_refusals`` the node soft-stops the couch and ends tracking.

Pure code, no ROS, no clock: times are arguments.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from couch_controller.errors import SettingsError


class Refusal(enum.Enum):
    """Why a tumour position (or the reference made from it) was refused."""

    MALFORMED = 'malformed'  # not a valid PointStamped (frame, NaN, zero stamp): the node's
    STALE = 'stale'
    FUTURE = 'future'
    NOT_AFTER_LAST = 'not_after_last'  # repeated or out of order
    DISPLACEMENT = 'displacement'
    SPEED = 'speed'
    EXCURSION = 'excursion'
    JOINT_LIMITS = 'joint_limits'  # the node's: the reference is out of the couch's reach


@dataclass(frozen=True)
class TumourLimits:
    """The plausibility bounds of tumour positions; see the module docstring."""

    max_age_s: float = 0.5
    max_future_s: float = 0.05
    max_displacement_m: float = 0.04
    max_speed_m_s: float = 0.3
    noise_m: float = 0.002
    speed_window_s: float = 0.5
    max_excursion_m: float = 0.05
    max_consecutive_refusals: int = 3

    def __post_init__(self) -> None:
        for name in ('max_age_s', 'max_future_s', 'max_displacement_m', 'max_speed_m_s',
                     'noise_m', 'speed_window_s', 'max_excursion_m'):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0.0):
                raise SettingsError(f'tumour limit {name} must be a finite number >= 0, '
                                 f'got {value!r}')
        if not (isinstance(self.max_consecutive_refusals, int)
                and self.max_consecutive_refusals >= 1):
            raise SettingsError('tumour limit max_consecutive_refusals must be an integer >= 1, '
                             f'got {self.max_consecutive_refusals!r}')


@dataclass
class RefusalCounts:
    """Refusals by kind: in all, and since the last :meth:`take_recent`."""

    total: dict[Refusal, int] = field(default_factory=dict)
    recent: dict[Refusal, int] = field(default_factory=dict)
    last_reason: str = ''

    def add(self, kind: Refusal, reason: str) -> None:
        self.total[kind] = self.total.get(kind, 0) + 1
        self.recent[kind] = self.recent.get(kind, 0) + 1
        self.last_reason = reason

    @property
    def count(self) -> int:
        return sum(self.total.values())

    def take_recent(self) -> dict[Refusal, int]:
        """The refusals since the last call (by kind), and start counting anew."""
        recent, self.recent = self.recent, {}
        return recent


class TumourGate:
    """Accepts or refuses tumour positions; see the module docstring."""

    def __init__(self, limits: TumourLimits = TumourLimits()):
        self.limits = limits
        self.counts = RefusalCounts()
        self.consecutive = 0
        self.accepted = 0
        # Accepted samples of the last speed_window_s: (t_s, (x, y, z) m). Plain floats: this
        # runs for every sample, and numpy's per-call overhead would dominate.
        self._recent: deque[tuple[float, tuple[float, float, float]]] = deque()

    @property
    def last_accepted_s(self) -> float | None:
        return self._recent[-1][0] if self._recent else None

    def refuse(self, kind: Refusal, reason: str) -> str:
        """Count a refusal (also one the node found) and return its reason."""
        self.counts.add(kind, reason)
        self.consecutive += 1
        return reason

    def check(self, t_s: float, position_m: np.ndarray, now_s: float) -> str | None:
        """None when the sample true at ``t_s`` is accepted (and then remembered), else the
        reason it is refused (counted)."""
        lim = self.limits
        p = np.asarray(position_m, dtype=float).reshape(3)
        if not (math.isfinite(t_s) and np.all(np.isfinite(p))):
            return self.refuse(Refusal.MALFORMED, 'tumour position or stamp not finite')
        age_s = now_s - t_s
        if age_s > lim.max_age_s:
            return self.refuse(Refusal.STALE, f'tumour position {age_s:.3f} s old; at most '
                                              f'{lim.max_age_s:g} s is accepted')
        if -age_s > lim.max_future_s:
            return self.refuse(Refusal.FUTURE, f'tumour position stamped {-age_s:.3f} s in the '
                                               f'future; at most {lim.max_future_s:g} s is '
                                               'accepted')
        last_s = self.last_accepted_s
        if last_s is not None and t_s <= last_s:
            what = 'repeated' if t_s == last_s else f'{last_s - t_s:.3f} s older than the last'
            return self.refuse(Refusal.NOT_AFTER_LAST, f'tumour position {what} (stamps must '
                                                       'increase)')
        x, y, z = (float(v) for v in p)
        distance_m = math.hypot(x, y, z)
        if distance_m > lim.max_displacement_m:
            return self.refuse(Refusal.DISPLACEMENT,
                               f'tumour displacement {1e3 * distance_m:.1f} mm beyond the '
                               f'plausible {1e3 * lim.max_displacement_m:.0f} mm')
        while self._recent and t_s - self._recent[0][0] > lim.speed_window_s:
            self._recent.popleft()
        for t0_s, (x0, y0, z0) in self._recent:
            jump_m = math.hypot(x - x0, y - y0, z - z0)
            allowed_m = lim.noise_m + lim.max_speed_m_s * (t_s - t0_s)
            if jump_m > allowed_m:
                return self.refuse(Refusal.SPEED,
                                   f'tumour moved {1e3 * jump_m:.1f} mm in {t_s - t0_s:.3f} s '
                                   f'(at most {1e3 * allowed_m:.1f} mm at '
                                   f'{1e3 * lim.max_speed_m_s:.0f} mm/s)')
        self._recent.append((float(t_s), (x, y, z)))
        self.consecutive = 0
        self.accepted += 1
        return None

    def check_offset(self, offset_m: np.ndarray) -> str | None:
        """None when a reference ``offset_m`` (3,) from the baseline is within the excursion
        limit, else the reason (counted)."""
        distance_m = float(np.linalg.norm(offset_m))
        if not math.isfinite(distance_m) or distance_m > self.limits.max_excursion_m:
            return self.refuse(Refusal.EXCURSION,
                               f'tracking reference {1e3 * distance_m:.1f} mm from the baseline,'
                               f' beyond the excursion limit '
                               f'{1e3 * self.limits.max_excursion_m:.0f} mm')
        return None

    @property
    def too_many(self) -> bool:
        """Refused ``max_consecutive_refusals`` times in a row: time to stop tracking."""
        return self.consecutive >= self.limits.max_consecutive_refusals
