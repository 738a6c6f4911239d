"""Statuses the couch could have sent: the bridge refuses the others.

A STATUS carries the joints' positions at the device's time in it (PROTOCOL.md). Between two
statuses no joint moves further than its speed limit allows in the time between their
stamps, so a status whose positions imply a faster joint is not the couch: a device that
stamps the present time on positions from before a hold-up of its loop (issue 31: 5.7 mm in
2.7 ms on legs limited to 20 mm/s), a frame corrupted past its CRC, a device clock that
leapt. Published, such a status is a couch that jumped, and the controller would act on it.

:class:`MotionCheck` judges each status against the last one it accepted, by the device's
own stamps (arrival times carry the line's and both hosts' delays): a joint that moved more
than ``margin × its limit × Δt + position_allowance`` is refused as implausible, and so is a
status stamped more than ``max_gap_s`` after the last accepted one (a clock that leapt:
anything is "consistent" over an hour); one stamped at or before it is refused as out of
order. Pure code: no clock, no rclpy; the limits come from the couch model
(``couch_kinematics``' ``velocity_limits``) through the caller.

What must not happen, and does not:

- The first status after the start and after ``reseed`` (the bridge's new handshake, a reset
  of the drive that went through) seeds the check: there is nothing to judge it by.
- A long genuine gap is consistent: the allowance grows with the stamp gap (1 s without
  statuses at the legs' full speed is 20 mm moved of 30 mm allowed).
- A run of refusals does not wedge the bridge unseen: after ``fault_after`` refusals in a
  row the check is ``faulted`` (the bridge reports a device fault at ERROR and stops the
  couch, which it can no longer see). It keeps refusing until a status consistent with the
  last accepted one comes — which, as the allowance grows with the gap, a couch within its
  joint range whose clock goes on sends within ``range / (margin × limit)`` of device time
  and ``max_gap_s`` — or until ``reseed``. It never re-seeds by itself: after a run of
  refusals it cannot tell whether the accepted status or the refused ones were wrong, and a
  device whose clock leapt ahead (every later status out of order) needs a reset or a new
  handshake to be believed again.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

#: How much faster than its limit a joint may seem to move between two statuses: the drive's
#: own overshoot of its speed limit, and a device's jitter between its encoders' latch and
#: its stamp.
DEFAULT_MARGIN = 1.5
#: What a joint may seem to move beyond that, m or rad: the protocol's fields round each
#: position to the µm (µrad), so the difference of two is off by up to 1 µ; twice that.
DEFAULT_POSITION_ALLOWANCE = 2e-6
#: Refusals in a row that make a device fault (0.1 s of the default 100 Hz stream).
DEFAULT_FAULT_AFTER = 10
#: The longest stamp gap judged, s: longer than the device's catch-up of a hold-up (1 s in
#: the mock device) and the host's link timeout (0.5 s, after which a new handshake seeds).
DEFAULT_MAX_GAP_S = 2.0
#: The longest reason kept, characters (it goes to the log and /diagnostics).
MAX_REASON_CHARS = 300


class Verdict(enum.Enum):
    SEEDED = 'seeded'  # the first after a start or a reseed: taken, nothing to judge it by
    ACCEPTED = 'accepted'
    OUT_OF_ORDER = 'out_of_order'  # stamped at or before the last accepted status
    IMPLAUSIBLE = 'implausible'  # a joint faster than its limit allows, or a leap of the clock


@dataclass(frozen=True)
class Judgement:
    """What the check made of one status; ``reason`` says why it was refused (empty when
    taken), ``fault_began`` that this refusal made the run a fault."""

    verdict: Verdict
    reason: str = ''
    fault_began: bool = False

    @property
    def accepted(self) -> bool:
        return self.verdict in (Verdict.SEEDED, Verdict.ACCEPTED)


def _cut(text: str) -> str:
    return text if len(text) <= MAX_REASON_CHARS else text[:MAX_REASON_CHARS - 1] + '…'


class MotionCheck:
    """Judges statuses by the joints' speed limits and the device's stamps.

    Args:
        velocity_limits: each joint's speed limit, m/s or rad/s (the model's
            ``velocity_limits``).
        joint_names, joint_units: for the reasons (``joint 3``, ``m or rad`` if not given).
        margin: how much faster than its limit a joint may seem to move (> 1).
        position_allowance: what a joint may seem to move beyond that, m or rad (>= 0).
        fault_after: refusals in a row that make a fault (>= 1).
        max_gap_s: the longest stamp gap judged, s (> 0).

    Raises:
        ValueError: a limit that is not finite and > 0, or a setting out of its range.
    """

    def __init__(self, velocity_limits: npt.ArrayLike, joint_names: Sequence[str] = (),
                 joint_units: Sequence[str] = (), margin: float = DEFAULT_MARGIN,
                 position_allowance: float = DEFAULT_POSITION_ALLOWANCE,
                 fault_after: int = DEFAULT_FAULT_AFTER,
                 max_gap_s: float = DEFAULT_MAX_GAP_S) -> None:
        limits = np.asarray(velocity_limits, dtype=np.float64)
        if limits.ndim != 1 or not limits.size or not np.all(np.isfinite(limits)) \
                or not np.all(limits > 0.0):
            msg = f'velocity limits must be finite and > 0, one per joint, got {limits.tolist()}'
            raise ValueError(msg)
        if not (math.isfinite(margin) and margin > 1.0):
            msg = f'margin must be a finite number > 1, got {margin!r}'
            raise ValueError(msg)
        if not (math.isfinite(position_allowance) and position_allowance >= 0.0):
            msg = f'position allowance must be finite and >= 0 m or rad, got {position_allowance!r}'
            raise ValueError(msg)
        if fault_after < 1:
            msg = f'fault_after must be >= 1 refusal, got {fault_after!r}'
            raise ValueError(msg)
        if not (math.isfinite(max_gap_s) and max_gap_s > 0.0):
            msg = f'max_gap_s must be finite and > 0 s, got {max_gap_s!r}'
            raise ValueError(msg)
        self.limits = limits
        n = limits.size
        self.names = list(joint_names) if len(joint_names) == n else [f'joint {k}' for k in range(n)]
        self.units = list(joint_units) if len(joint_units) == n else ['m or rad'] * n
        self.margin = float(margin)
        self.position_allowance = float(position_allowance)
        self.fault_after = int(fault_after)
        self.max_gap_us = round(max_gap_s * 1e6)
        self._last: tuple[int, np.ndarray] | None = None  # (device time µs, positions)
        self.accepted = 0  # seeds included
        self.seeds = 0
        self.refused_implausible = 0
        self.refused_out_of_order = 0
        self.consecutive_refusals = 0
        self.faults = 0  # runs of refusals that became a fault
        self.last_reason = ''

    @property
    def faulted(self) -> bool:
        """``fault_after`` or more refusals in a row, and no status taken since."""
        return self.consecutive_refusals >= self.fault_after

    def reseed(self) -> None:
        """Forget the last accepted status: the next one seeds the check (a new handshake, a
        reset of the drive). The counts stay; a fault ends."""
        self._last = None
        self.consecutive_refusals = 0

    def judge(self, time_us: int, positions: npt.ArrayLike) -> Judgement:
        """Take or refuse a status stamped ``time_us`` (the device's µs) with ``positions``
        (m or rad, one per joint)."""
        q = np.asarray(positions, dtype=np.float64)
        if q.shape != self.limits.shape or not np.all(np.isfinite(q)):
            return self._refuse(Verdict.IMPLAUSIBLE, f'status at {time_us * 1e-6:.6f} s: positions '
                                f'{q.tolist()!r} are not {self.limits.size} finite values')
        if self._last is None:
            self._last = (time_us, q.copy())
            self.accepted += 1
            self.seeds += 1
            self.consecutive_refusals = 0
            return Judgement(Verdict.SEEDED)
        last_us, last_q = self._last
        gap_us = time_us - last_us
        if gap_us <= 0:
            return self._refuse(Verdict.OUT_OF_ORDER, (
                f'status at {time_us * 1e-6:.6f} s out of order: stamped {-gap_us * 1e-6:.6f} s '
                f'before the last accepted one ({last_us * 1e-6:.6f} s)'))
        if gap_us > self.max_gap_us:
            return self._refuse(Verdict.IMPLAUSIBLE, (
                f'status at {time_us * 1e-6:.6f} s: {gap_us * 1e-6:.3f} s after the last '
                f'accepted one, beyond the {self.max_gap_us * 1e-6:g} s that can be judged (a '
                'device clock that leapt?)'))
        gap_s = gap_us * 1e-6
        moved = np.abs(q - last_q)
        allowed = self.margin * self.limits * gap_s + self.position_allowance
        beyond = moved > allowed
        if beyond.any():
            k = int(np.argmax(moved / allowed))
            unit = self.units[k]
            return self._refuse(Verdict.IMPLAUSIBLE, (
                f'status at {time_us * 1e-6:.6f} s implausible: {self.names[k]} moved '
                f'{moved[k]:.6f} {unit} in {gap_s * 1e3:.3f} ms of device time '
                f'({moved[k] / gap_s:.4g} {unit}/s), beyond {self.margin:g} × its limit of '
                f'{self.limits[k]:g} {unit}/s (allowed {allowed[k]:.6f} {unit})'))
        self._last = (time_us, q.copy())
        self.accepted += 1
        self.consecutive_refusals = 0
        return Judgement(Verdict.ACCEPTED)

    def _refuse(self, verdict: Verdict, reason: str) -> Judgement:
        if verdict is Verdict.OUT_OF_ORDER:
            self.refused_out_of_order += 1
        else:
            self.refused_implausible += 1
        self.consecutive_refusals += 1
        began = self.consecutive_refusals == self.fault_after
        if began:
            self.faults += 1
        self.last_reason = _cut(reason)
        return Judgement(verdict, self.last_reason, began)
