"""Which couch states the controller believes: joint states and table-top poses that a couch
could physically have reported.

The controller plans corrections from the couch's reported joints and judges them settled on
them, so an encoder that glitches (a jump of a few millimetres for a frame or a second, with
the table-top pose computed from it and every frame's checksum valid) would otherwise be
planned from and end in a wrong position reported as settled. Redundant sensing on medical
and industrial axes answers this by comparing each measure with what the axis could have
done (and with a second measure); :class:`StateCheck` does the first, joint by joint, and
:class:`PoseCrossCheck` the second, the drive's table-top pose against the forward
kinematics of the joints it reported with it.

A joint state is **plausible** when every joint is where it could be, by the state's own
stamps, since the last accepted state ``(q0, t0)`` with the velocity ``v0`` estimated from
the accepted states before it (over at least ``velocity_baseline_s``):

- not faster than its speed limit × ``margin``: ``|q − q0| ≤ V·m·dt + noise``;
- not speeding up faster than its acceleration limit × ``margin``: ``q`` lies between where
  the joint would be had it stopped at once (``q0``) and where it would be coasting
  (``q0 + v0·dt``), widened by ``½·A·m·dt²`` (speeding up or reversing) and by what the
  velocity estimate does not know (``(A·m·b + 2·noise/b)·dt``, b the estimate's baseline)
  and ``noise``. Slowing down faster than the limit is possible (the brakes of an e-stop
  stop a couch at once), speeding up faster is not.

``noise`` is the position allowance of the measure itself (quantization, jitter): 20 µm
(µrad) by default, twenty times the serial protocol's 1 µm. The allowance grows with the
stamp gap, so a state that arrives after a long silence is judged by what the couch could
have done meanwhile, not refused for the gap.

A refused state is not believed; the last accepted one stays the couch's position. A run of
refusals (``fault_count`` or more in a row spanning ``fault_after_s`` of stamps) or
``fault_per_s`` runs of them beginning within a second is an **encoder fault**. A state is **confirmed**
when accepted states without a refusal between them span ``confirm_s`` (and number
``confirm_count``): a correction is planned only from a confirmed state, and a correction is
settled only while confirmed. The first state after a start or a :meth:`StateCheck.reseed`
(an operator's reset of the fault) is taken as the seed; until a state is first confirmed,
one inconsistent with the seed starts the chain again from itself (the seed itself may have
been the glitch), after that it is refused.

Nothing here imports rclpy or reads a clock: stamps are arguments, in ns.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from couch_controller.errors import SettingsError
from couch_interfaces.quoting import quote
from couch_kinematics.errors import KinematicsError
from couch_kinematics.poses import pose_residual

FloatArray = npt.NDArray[np.float64]

@dataclass(frozen=True)
class PlausibilitySettings:
    """What the controller allows a reported couch state to have done.

    The defaults are stated in the module docstring; every one is a parameter of the
    controller node (``state_*``).
    """

    margin: float = 1.5  # the joints' speed and acceleration limits × this
    noise_m: float = 2e-5  # the position allowance of a prismatic joint's measure, m
    noise_rad: float = 2e-5  # and of a revolute joint's, rad
    velocity_baseline_s: float = 0.02  # the velocity is estimated over at least this, s
    fault_after_s: float = 0.05  # refusals in a row spanning this long (stamps) fault, s
    fault_count: int = 3  # and numbering at least this many
    fault_per_s: int = 5  # or this many runs of refusals beginning within a second of stamps
    confirm_s: float = 0.1  # accepted states without a refusal spanning this confirm, s
    confirm_count: int = 3  # and numbering at least this many
    pose_bound_m: float = 1e-3  # |table-top pose − FK(joints)|: translation beyond faults, m
    pose_bound_rad: float = math.radians(0.25)  # and rotation, rad
    pose_match_s: float = 0.002  # a pose and a joint state this close in stamps pair, s

    def __post_init__(self) -> None:
        for name in ('margin', 'noise_m', 'noise_rad', 'velocity_baseline_s', 'fault_after_s',
                     'confirm_s', 'pose_bound_m', 'pose_bound_rad', 'pose_match_s'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise SettingsError(f'plausibility setting {name} must be a finite number > 0, '
                                    f'got {value!r}')
        if self.margin < 1.0:
            raise SettingsError(f'plausibility setting margin must be at least 1 (the limits '
                                f'themselves), got {self.margin!r}')
        for name in ('fault_count', 'fault_per_s', 'confirm_count'):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise SettingsError(f'plausibility setting {name} must be an integer >= 1, '
                                    f'got {value!r}')


@dataclass(frozen=True)
class Verdict:
    """What :meth:`StateCheck.offer` made of a state: ``accepted``, else ``reason``; and
    ``fault``, the encoder fault it completes (None if none)."""

    accepted: bool
    reason: str | None = None
    fault: str | None = None


class StateCheck:
    """Joint states against the joints' limits; see the module docstring.

    Args:
        names: the joints' names, in contract order (for the reasons).
        units: ``'m'`` or ``'rad'`` per joint.
        speed_limit: per joint, m/s or rad/s.
        accel_limit: per joint, m/s² or rad/s².
    """

    def __init__(self, names: Sequence[str], units: Sequence[str], speed_limit: npt.ArrayLike,
                 accel_limit: npt.ArrayLike,
                 settings: PlausibilitySettings = PlausibilitySettings()) -> None:
        self.names, self.units, self.settings = tuple(names), tuple(units), settings
        s = settings
        self.speed = np.asarray(speed_limit, dtype=float) * s.margin
        self.accel = np.asarray(accel_limit, dtype=float) * s.margin
        self.noise = np.array([s.noise_m if u == 'm' else s.noise_rad for u in self.units])
        if not (self.speed.shape == self.accel.shape == self.noise.shape == (len(self.names),)):
            raise SettingsError('plausibility: one speed and acceleration limit per joint')
        self.accepted = 0
        self.refused = 0
        self.faults = 0
        self.last_refusal: str | None = None
        self.fault: str | None = None  # the encoder fault found, until reseed()
        self.reseed()

    def reseed(self) -> None:
        """Start again from the next state (an operator's reset of an encoder fault)."""
        # Accepted states (stamp ns, joints) since the last refusal or seed, newest last; only
        # what the velocity estimate and the confirmation need is kept.
        self._history: deque[tuple[int, FloatArray]] = deque(maxlen=64)
        self._chain_start_ns: int | None = None
        self._chain_count = 0
        self._trusted = False  # a state has been confirmed since the seed
        self._run_start_ns: int | None = None  # the last accepted stamp before the refusals
        self._run = 0
        self._recent_refusals: deque[int] = deque()
        self.fault = None

    # ------------------------------------------------------------ what the controller reads

    @property
    def last(self) -> tuple[int, FloatArray] | None:
        """The last accepted state: (stamp ns, joints)."""
        return self._history[-1] if self._history else None

    @property
    def confirmed(self) -> bool:
        """The last accepted state is confirmed (see the module docstring)."""
        return self.unconfirmed_reason() is None

    def unconfirmed_reason(self) -> str | None:
        """Why the couch's state is not confirmed, or None when it is."""
        if self.fault is not None:
            return f'encoder fault: {self.fault}'
        last = self.last
        if last is None or self._chain_start_ns is None:
            return 'no couch state accepted yet'
        s = self.settings
        span_s = (last[0] - self._chain_start_ns) * 1e-9
        if self._run:
            return (f'the last {self._run} couch state(s) were implausible: '
                    f'{self.last_refusal}')
        if span_s < s.confirm_s or self._chain_count < s.confirm_count:
            return (f'couch state not confirmed yet: {self._chain_count} consistent state(s) '
                    f'over {span_s:.3f} s, {s.confirm_count} over {s.confirm_s:g} s needed')
        return None

    # ------------------------------------------------------------ states

    def offer(self, position: npt.ArrayLike, stamp_ns: int) -> Verdict:
        """A reported state (shape (n,), m or rad, stamped ``stamp_ns``, newer than the last
        one offered: the caller drops older ones)."""
        q = np.asarray(position, dtype=float)
        last = self.last
        if last is None:
            self._accept(q, stamp_ns, seed=True)
            return Verdict(True)
        why = self._implausible(q, stamp_ns)
        if why is None:
            self._accept(q, stamp_ns, seed=False)
            return Verdict(True)
        self.refused += 1
        self.last_refusal = quote(why)
        if not self._trusted:
            # The seed, not this state, may have been the glitch: start again from here.
            self._history.clear()
            self._accept(q, stamp_ns, seed=True)
            return Verdict(True, reason=f'{self.last_refusal}; not confirmed yet: starting again '
                                        'from this state')
        return Verdict(False, self.last_refusal, self._refusal_fault(stamp_ns))

    def _accept(self, q: FloatArray, stamp_ns: int, *, seed: bool) -> None:
        self.accepted += 1
        if seed or self._run:
            self._chain_start_ns, self._chain_count = stamp_ns, 0
        self._run, self._run_start_ns = 0, None
        self._history.append((stamp_ns, q.copy()))
        self._chain_count += 1
        if self.fault is None and self._chain_start_ns is not None and not self._trusted:
            s = self.settings
            self._trusted = ((stamp_ns - self._chain_start_ns) * 1e-9 >= s.confirm_s
                             and self._chain_count >= s.confirm_count)

    def _refusal_fault(self, stamp_ns: int) -> str | None:
        s = self.settings
        last = self.last
        assert last is not None  # refusals compare with an accepted state
        self._run += 1
        if self._run_start_ns is None:
            self._run_start_ns = last[0]
        recent = self._recent_refusals  # when each run of refusals began
        if self._run == 1:
            recent.append(stamp_ns)
        while recent and stamp_ns - recent[0] > 1_000_000_000:
            recent.popleft()
        span_s = (stamp_ns - self._run_start_ns) * 1e-9
        if self._run >= s.fault_count and span_s >= s.fault_after_s:
            fault = (f'{self._run} implausible couch states in a row over {span_s:.3f} s '
                     f'(the last: {self.last_refusal})')
        elif len(recent) >= s.fault_per_s:
            fault = (f'{len(recent)} runs of implausible couch states within 1 s '
                     f'(the last: {self.last_refusal})')
        else:
            return None
        if self.fault is None:
            self.fault = quote(fault)
            self.faults += 1
        return self.fault

    def _velocity(self) -> tuple[FloatArray, FloatArray]:
        """The last accepted state's velocity (per joint) and what the estimate may miss."""
        history, s = self._history, self.settings
        t1, q1 = history[-1]
        for t0, q0 in reversed(history):
            b = (t1 - t0) * 1e-9
            if b >= s.velocity_baseline_s:
                return (q1 - q0) / b, self.accel * b + 2.0 * self.noise / b
        # Too short a history to estimate: anything up to the speed limit, either way.
        return np.zeros_like(q1), self.speed.copy()

    def _implausible(self, q: FloatArray, stamp_ns: int) -> str | None:
        last = self.last
        assert last is not None
        t0_ns, q0 = last
        dt = (stamp_ns - t0_ns) * 1e-9
        if not dt > 0.0:
            return f'stamped {-dt:.6f} s before the last accepted couch state'
        if q.shape != q0.shape or not np.all(np.isfinite(q)):
            return 'not a finite position per joint'
        v0, v_unknown = self._velocity()
        step = q - q0
        speed_reach = self.speed * dt + self.noise
        coast = v0 * dt
        widen = 0.5 * self.accel * dt * dt + v_unknown * dt + self.noise
        low = np.minimum(0.0, coast) - widen
        high = np.maximum(0.0, coast) + widen
        too_fast = np.abs(step) > speed_reach
        too_sudden = (step < low) | (step > high)
        bad = np.flatnonzero(too_fast | too_sudden)
        if bad.size == 0:
            return None
        j = int(bad[np.argmax(np.abs(step[bad]) - speed_reach[bad])])
        scale, unit = (1e3, ' mm') if self.units[j] == 'm' else (math.degrees(1.0), '°')
        name, margin = self.names[j], self.settings.margin
        if too_fast[j]:
            return (f'joint {name} moved {scale * step[j]:.3f}{unit} in {dt * 1e3:.1f} ms of '
                    f'stamps, {abs(step[j]) / dt * scale:.1f}{unit}/s against its limit of '
                    f'{self.speed[j] / margin * scale:.1f}{unit}/s (× {margin:g} allowed)')
        return (f'joint {name} moved {scale * step[j]:.3f}{unit} in {dt * 1e3:.1f} ms of stamps '
                f'where its acceleration limit (× {margin:g}) allows {scale * low[j]:.3f} to '
                f'{scale * high[j]:.3f}{unit} from its last speed of {scale * v0[j]:.1f}{unit}/s')


class PoseCrossCheck:
    """The drive's table-top pose against the forward kinematics of the joints it reported
    with it (the same stamp, within ``pose_match_s``).

    A pose is believed once the joint state it pairs with was accepted and the two agree
    within the bound; one that disagrees is refused, and a run of refusals (as for joint
    states) is a fault. The question is whether the drive's pose agrees with its joints: a
    stamp at which one pose agreed does not count towards the run when another pose of it
    (a spoof stamped alike, on the drive's topic) disagrees. The bound allows for what lies
    between the joints and the table top: the hexapod's extension turns on its hinge under
    acceleration (0.35 mm, 0.07° in a correction of 4, −12, 6 mm and 1.5, 0.4, −0.6°), which
    no joint measures.

    Args:
        forward: the model's forward kinematics (joints → (4, 4)); it raises
            ``KinematicsError`` for joints without a pose.
    """

    #: Poses and accepted joint states kept to pair with each other.
    KEPT = 16

    def __init__(self, forward: Callable[[FloatArray], FloatArray],
                 settings: PlausibilitySettings = PlausibilitySettings()) -> None:
        self.forward, self.settings = forward, settings
        self._joints: deque[tuple[int, FloatArray]] = deque(maxlen=self.KEPT)
        self._poses: deque[tuple[int, FloatArray]] = deque(maxlen=self.KEPT)
        self.believed: tuple[int, FloatArray] | None = None  # the last believed pose
        self.accepted = 0
        self.refused = 0
        self.unpaired = 0
        self.last_refusal: str | None = None
        self.fault: str | None = None
        self._run = 0
        self._run_start_ns: int | None = None
        self._agreed: deque[int] = deque(maxlen=self.KEPT)  # joint stamps a pose agreed with

    def reseed(self) -> None:
        self._joints.clear()
        self._poses.clear()
        self._agreed.clear()
        self.fault, self._run, self._run_start_ns = None, 0, None

    def joints(self, stamp_ns: int, q: FloatArray) -> list[Verdict]:
        """An accepted joint state; returns the verdicts on the poses it pairs with."""
        self._joints.append((stamp_ns, np.asarray(q, dtype=float)))
        return self._pair()

    def pose(self, stamp_ns: int, table_top2room: FloatArray) -> list[Verdict]:
        """A reported table-top pose (4, 4); returns the verdicts of the poses that paired
        now (with a joint state come before; an unpaired one waits for a later one)."""
        poses = self._poses
        if len(poses) == poses.maxlen:
            # Full (a flood of poses stamped ahead, on the drive's topic): the one stamped
            # farthest ahead goes, not the oldest, which is the drive's own waiting for its
            # joint state (a flood once pushed those out, and the drive's pose seemed never
            # to agree with its joints).
            poses.remove(max(poses, key=lambda p: p[0]))
        poses.append((stamp_ns, np.asarray(table_top2room, dtype=float)))
        return self._pair()

    def _pair(self) -> list[Verdict]:
        match_ns = round(self.settings.pose_match_s * 1e9)
        verdicts = []
        newest_joints_ns = self._joints[-1][0] if self._joints else None
        kept: deque[tuple[int, FloatArray]] = deque(maxlen=self.KEPT)
        for stamp_ns, pose in self._poses:
            joints = min(self._joints, key=lambda j: abs(j[0] - stamp_ns), default=None)
            if joints is not None and abs(joints[0] - stamp_ns) <= match_ns:
                verdicts.append(self._compare(stamp_ns, pose, joints))
            elif newest_joints_ns is not None and newest_joints_ns - stamp_ns > match_ns:
                self.unpaired += 1  # its joint state was refused, or never came
            else:
                kept.append((stamp_ns, pose))
        self._poses = kept
        return verdicts

    def _compare(self, stamp_ns: int, pose: FloatArray, joints: tuple[int, FloatArray]) -> Verdict:
        s = self.settings
        joints_ns, q = joints
        try:
            translation_m, rotation_rad = pose_residual(self.forward(q), pose)
        except KinematicsError as err:
            why = f'the joints reported with it have no pose: {err}'
        else:
            if translation_m <= s.pose_bound_m and rotation_rad <= s.pose_bound_rad:
                self.accepted += 1
                self._run, self._run_start_ns = 0, None
                self._agreed.append(joints_ns)
                if self.believed is None or stamp_ns >= self.believed[0]:
                    self.believed = (stamp_ns, pose)
                return Verdict(True)
            why = (f'table-top pose {translation_m * 1e3:.3f} mm, '
                   f'{math.degrees(rotation_rad):.3f}° from the forward kinematics of the '
                   f'joints reported with it (bound {s.pose_bound_m * 1e3:g} mm, '
                   f'{math.degrees(s.pose_bound_rad):g}°)')
        self.refused += 1
        self.last_refusal = quote(why)
        if joints_ns in self._agreed:
            return Verdict(False, self.last_refusal)  # the drive's own pose of it agreed
        self._run += 1
        if self._run_start_ns is None:
            self._run_start_ns = stamp_ns
        span_s = (stamp_ns - self._run_start_ns) * 1e-9
        fault = None
        if self._run >= s.fault_count and span_s >= s.fault_after_s - s.pose_match_s:
            if self.fault is None:
                self.fault = quote(f'{self._run} table-top poses in a row over {span_s:.3f} s '
                                   f'disagree with the joints (the last: {why})')
            fault = self.fault
        return Verdict(False, self.last_refusal, fault)
