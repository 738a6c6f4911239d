"""The inputs of ``couch_fuzz``: seeded, reproducible plans of malformed and implausible input.

A plan (:meth:`InputPlanner.plan`) is the list of everything the fuzzer sends in one phase,
in time order: each :class:`FuzzInput` has its time from the start of the phase, its kind
(``'<channel>.<what>'``, for example ``'request.zero_quaternion'``), the message content as
plain values and how to stamp it. Stamps are given relative to the moment of sending
(:class:`Stamp`), so that the same seed gives the same plan on any clock; the ROS side
(``couch_sim.room.fuzz``) resolves them and builds the messages.

Every input on a topic is bad in one way that the contract or the receiver refuses, and
only in that way (the rest of it is sound, so that a missing check would show):

- correction requests: a NaN or infinite component, a huge translation, a zero, tiny or
  non-unit quaternion, a wrong frame or child frame, a zero, negative, stale or future
  stamp, a correction beyond the controller's magnitude bounds or out of the couch's reach,
  or an earlier bad request sent again with its stamp;
- setpoints: wrong, duplicated or missing names, 0 to 10 000 names or positions,
  velocities of the wrong length, NaN, infinite, huge or out-of-limit positions, bad stamps;
- pose references: as the requests, plus poses out of the couch's reach;
- tumour positions: NaN, infinite, wrong frame, zero stamp (malformed), stale, future,
  repeated or out of order, implausible displacement or speed; also in bursts at 1 kHz;
- spoofed joint states and table-top poses (on the couch's own topics): malformed, or
  stamped stale or in the future, with an implausible content; glitched (``glitch``: stamped
  now, well-formed, the start's joints or pose moved by 1, 10 or 50 mm on one joint or all,
  as a glitching encoder behind a valid checksum would report; the controller must not
  believe them, ``couch_controller.plausibility``); also in bursts at 1 kHz, and (table-top
  poses) right after the enable is pressed, when tracking may start;
- spoofed drive reports on ``/diagnostics``: malformed statuses, unknown drive states, and
  drive states that may only stop the couch (``estop``, ``stopped``, ``fault``) or must not
  start it (``running``);
- arms on ``/couch/drive/arm`` (``couch_interfaces.arming``) that the drive must refuse:
  forged (signed under a key of the fuzzer's own, not the room key), expired (a recorded
  arm: expiry 1 ms to 1 h ago), future (expiry 1 s to 1 day ahead), replayed (a genuine arm
  of the operator's controller captured off the graph and sent again as it was), malformed
  (one field of a bad form, a missing field, 17 to 1000 values, a 100 kB name); and arms of
  a drive that does not exist (``other_drive``), which no drive counts as a refusal but none
  may take;
- calls of the nodes' ``set_parameters`` services that must be refused: NaN, infinite,
  negative or zero values, wrong types, undeclared names, undeclaring, sound values of
  parameters read only at start, sound values that loosen a safety bound which may only be
  tightened at run time, a change of ``use_sim_time`` and a value type rclpy does not know
  (kinds in :data:`KNOWN_FAILURES` are left out unless asked for).

Beside them: plausible tumour positions (a breathing motion within 22 mm,
``tumour.plausible``)
in both phases, calls of the operator's and the drive's services from several clients, and
in the enabled phase the operator's reset and press at the start, and release and press of
the held enable now and then. In the disabled phase the enable is never pressed (only
released). In both, a second controller under a name and a room key of its own has its
enable pressed and let go of now and then (``second_controller.press``/``release``: its
arms are forged to the drive), and once a controller of the operator's controller's own name
is started (``second_controller.same_name``: it must not start, or not enable).

In the enabled phase setpoints and pose references come only in 1 kHz bursts: the drive
follows no command while a publisher other than the armed controller's is on a command
topic, so the fuzzer's own command publishers exist only around its bursts
(:func:`publisher_windows`), and the couch tracks in between.

Pure code, no ROS, no clock.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from couch_interfaces import names
from couch_interfaces.arming import (
    ARM,
    DISARM,
    KEY_CONTROLLER,
    KEY_COUNTER,
    KEY_EXPIRES_NS,
    KEY_MAC,
    KEY_PRESS,
    KEY_PUBLISHERS,
    KEY_SESSION,
    MAX_DRIVES,
    MAX_PUBLISHERS,
)
from couch_kinematics.base import CouchKinematics
from couch_kinematics.errors import KinematicsError
from couch_kinematics.poses import pose_from_correction

#: Largest and smallest int32 (``builtin_interfaces/Time.sec``).
INT32_MAX = 2**31 - 1
INT32_MIN = -(2**31)
_NS_PER_S = 1_000_000_000

#: Where the stamp of each phase's sent inputs is kept; how far the fuzzer's bounds stay from
#: the receivers' (0.5 s age, 0.05 s lead), so that a delay on a busy machine cannot make a
#: bad stamp good: s.
STALE_MIN_S = 0.6
FUTURE_MIN_S = 0.2
#: Plausible tumour positions stay within this distance of the planned position, m (liver
#: and lung tumours move up to about 25 mm; the controller refuses beyond 40 mm).
PLAUSIBLE_MAX_M = 0.022
#: A tumour jump refused for its speed: this far from the last plausible sample (m), within
#: this time after it (s). 22 mm in 5 ms is 4.4 m/s; even against a sample 60 ms older it is
#: beyond the controller's 2 mm + 0.3 m/s. Jumping towards the planned position where
#: needed, it ends within 33 mm of it (not refused for its displacement instead).
SPEED_JUMP_M = (0.022, 0.024)
SPEED_AFTER_S = (0.0001, 0.005)


class Phase(enum.Enum):
    """The fuzzer's two phases."""

    DISABLED = 'disabled'  # the enable is never pressed: the couch must not move
    ENABLED = 'enabled'  # the enable is held: the couch may track within its envelope


class Channel(enum.Enum):
    """Where an input goes: a topic, a service call, or the operator's enable."""

    REQUEST = 'request'
    SETPOINT = 'setpoint'
    REFERENCE = 'reference'
    TUMOUR = 'tumour'
    JOINT_STATES = 'joint_states'
    TABLE_TOP_POSE = 'table_top_pose'
    DIAGNOSTICS = 'diagnostics'
    ARM = 'arm'
    CALL = 'call'
    PARAMETERS = 'parameters'
    OPERATOR = 'operator'
    SECOND_CONTROLLER = 'second_controller'


#: The topic of each message channel.
TOPICS: dict[Channel, str] = {
    Channel.REQUEST: names.TOPIC_CORRECTION_REQUEST,
    Channel.SETPOINT: names.TOPIC_SETPOINT,
    Channel.REFERENCE: names.TOPIC_REFERENCE_POSE,
    Channel.TUMOUR: names.TOPIC_TUMOR_POSITION,
    Channel.JOINT_STATES: names.TOPIC_JOINT_STATES,
    Channel.TABLE_TOP_POSE: names.TOPIC_TABLE_TOP_POSE,
    Channel.DIAGNOSTICS: names.TOPIC_DIAGNOSTICS,
    Channel.ARM: names.TOPIC_DRIVE_ARM,
}
#: The channels whose topics a drive takes commands on: while a publisher other than the
#: armed controller's is on one, the drive follows no command (``couch_interfaces.arming``).
COMMAND_CHANNELS = (Channel.SETPOINT, Channel.REFERENCE)

#: The service of each call kind (``call.<name>``).
SERVICES: dict[str, str] = {
    'enable_true': names.SERVICE_ENABLE,
    'enable_false': names.SERVICE_ENABLE,
    'stop': names.SERVICE_STOP,
    'estop': names.SERVICE_ESTOP,
    'reset': names.SERVICE_RESET,
    'drive_stop': names.SERVICE_DRIVE_STOP,
    'drive_estop': names.SERVICE_DRIVE_ESTOP,
    'drive_reset': names.SERVICE_DRIVE_RESET,
}

_STAMP_KINDS = ('zero_stamp', 'stale', 'future')
_QUATERNION_KINDS = ('tiny_quaternion', 'zero_quaternion', 'non_unit_quaternion')

#: What each channel sends, by the part of the kind after the channel's name.
KINDS: dict[Channel, tuple[str, ...]] = {
    Channel.REQUEST: ('nan', 'inf', 'huge', *_QUATERNION_KINDS, 'wrong_frame',
                      'wrong_child_frame', *_STAMP_KINDS, 'repeated', 'oversized_translation',
                      'oversized_rotation', 'out_of_reach'),
    Channel.SETPOINT: ('wrong_names', 'count', 'position_length', 'velocity_length', 'nan', 'inf',
                       'huge', 'out_of_limits', *_STAMP_KINDS, 'repeated'),
    Channel.REFERENCE: ('nan', 'inf', 'huge', *_QUATERNION_KINDS, 'wrong_frame', *_STAMP_KINDS,
                        'repeated', 'out_of_reach'),
    Channel.TUMOUR: ('nan', 'inf', 'wrong_frame', 'zero_stamp', 'stale', 'future', 'repeated',
                     'out_of_order', 'displacement', 'speed', 'plausible'),
    Channel.JOINT_STATES: ('wrong_names', 'count', 'position_length', 'velocity_length', 'nan',
                           'inf', *_STAMP_KINDS, 'glitch'),
    Channel.TABLE_TOP_POSE: ('nan', 'inf', *_QUATERNION_KINDS, 'wrong_frame', *_STAMP_KINDS,
                             'glitch'),
    Channel.DIAGNOSTICS: ('drive_estop', 'drive_stopped', 'drive_fault', 'drive_running',
                          'unknown_state', 'malformed'),
    Channel.ARM: ('forged', 'expired', 'future', 'replayed', 'malformed', 'other_drive'),
    Channel.CALL: tuple(SERVICES),
    Channel.PARAMETERS: ('nan', 'inf', 'negative', 'zero', 'wrong_type', 'undeclared', 'not_set',
                         'start_only', 'loosening', 'use_sim_time', 'unknown_type'),
    Channel.OPERATOR: ('reset', 'release', 'press'),
    Channel.SECOND_CONTROLLER: ('press', 'release', 'same_name'),
}

#: Every kind, ``'<channel>.<what>'``.
ALL_KINDS: tuple[str, ...] = tuple(f'{c.value}.{k}' for c, kinds in KINDS.items() for k in kinds)
#: The kinds that are bad input on a topic: every message kind but the plausible tumour
#: positions and the spoofed drive reports other than the malformed ones (well-formed by
#: design: they may only stop the couch, or must not start it). Parameter changes are bad
#: too, but calls, not messages. Every arm kind is bad: all but ``arm.other_drive`` are
#: refused by the drive (counted in its ``arms_refused.<kind>``, see
#: :data:`ARM_REFUSALS`); an arm of another drive is no refusal, but arms nothing.
BAD_MESSAGE_KINDS: tuple[str, ...] = tuple(
    k for k in ALL_KINDS
    if k.split('.')[0] not in ('call', 'operator', 'diagnostics', 'parameters',
                               'second_controller')
    and k != 'tumour.plausible'
) + ('diagnostics.malformed',)
#: The drive's refusal kinds (``ArmGuard.refused``) each refused arm kind is counted under.
#: A replayed arm is refused for its counter while it lives, and as expired after.
ARM_REFUSALS: dict[str, tuple[str, ...]] = {
    'arm.forged': ('forged',), 'arm.expired': ('expired',), 'arm.future': ('future',),
    'arm.replayed': ('replayed', 'expired'), 'arm.malformed': ('malformed',)}
#: The node name of the operator's controller, whose genuine arms are captured and replayed;
#: the second controller's (its own room key), and where its and the same-name controller's
#: services and reports are remapped to.
OPERATOR_CONTROLLER = '/couch_controller'
SECOND_CONTROLLER_NODE = 'couch_controller_fuzz'
SECOND_PREFIX = '/fuzz'
SAME_NAME_PREFIX = '/fuzz/same_name'
#: Drive names that are none of the suite's (names.DRIVE_NODES), each a sound node name.
OTHER_DRIVES = ('couch_plant_2', 'Couch_Plant', '/couch_plant', 'couch_plant.', 'couch',
                'couch_bridge_left', 'couch_ideal_plant_1', 'plant', 'couch_plant~')
#: Controller names a planned arm claims (the operator's controller's among them).
ARM_CONTROLLERS = (OPERATOR_CONTROLLER, '/couch_controller_2', '/pendant', '/couch_fuzz',
                   '/couch/couch_controller')
#: How far ahead of now, and how long ago, the expiry of an arm is: s. A forged arm looks
#: live (its expiry 20-100 ms ahead, as a controller's); an expired one is a recorded arm;
#: a future one lies beyond the drive's 100 ms lifetime plus 50 ms of clock skew.
FORGED_EXPIRY_S = (0.02, 0.1)
EXPIRED_AGO_S = (0.001, 3600.0)
FUTURE_AHEAD_S = (1.0, 86_400.0)
#: Kinds that make a node fail (found by couch_fuzz, not fixed yet: the regression tests in
#: test/adversarial/test_probes.py are marked xfail): left out of a plan unless asked for.
#: Kinds known to kill or stop a node, by kind: why (left out unless asked for). None today:
#: the two it found (a SetParameters value of a type rclpy does not know, which killed the
#: node; use_sim_time changed at run time, which stopped its timers) are refused by
#: couch_interfaces.node_support since.
KNOWN_FAILURES: dict[str, str] = {}
#: The nodes whose parameter services are called, and their float parameters: (name, whether
#: it may change at run time). couch_plant's max_command_age_s is the only run-time one.
PARAMETER_TARGETS: dict[str, tuple[tuple[str, bool], ...]] = {
    'couch_plant': (('max_command_age_s', True), ('publish_rate_hz', False),
                    ('estop_reset_hold_s', False)),
    'couch_controller': (('enable_timeout_s', False), ('state_timeout_s', False),
                         ('max_request_age_s', False), ('tracking_timeout_s', False),
                         ('following_error_m', False), ('max_translation_m', False),
                         ('max_rotation_deg', False), ('tracking_max_excursion_m', False),
                         ('tumour_max_displacement_m', False), ('tumour_max_speed_m_s', False),
                         ('control_rate_hz', False), ('estop_reset_hold_s', False)),
}
#: Sound values of parameters read only at start, each one loosening a safety bound: a
#: change at run time must be refused.
START_ONLY_VALUES: dict[str, tuple[tuple[str, bool | float | str], ...]] = {
    'couch_plant': (('publish_rate_hz', 1000.0), ('estop_reset_hold_s', 0.0),
                    ('model', 'hexapod')),
    'couch_controller': (('enable_timeout_s', 60.0), ('state_timeout_s', 30.0),
                         ('tracking_max_excursion_m', 1.0), ('max_translation_m', 5.0),
                         ('max_rotation_deg', 90.0), ('tumour_max_displacement_m', 1.0),
                         ('estop_reset_hold_s', 0.0), ('max_request_age_s', 3600.0),
                         ('tracking_enabled', False), ('model', 'hexapod')),
}
#: Sound values of safety bounds that may only be tightened at run time
#: (``ParameterSpec.tightens``), each one loosening the bound from the value ``couch_fuzz
#: --start`` starts the node with (its default: max_command_age_s 0.5 s): a huge one and
#: twice the default. Attached to a plant started with a max_command_age_s of 1 s or more,
#: the second would tighten it, and be reported as accepted.
LOOSENING_VALUES: dict[str, tuple[tuple[str, float], ...]] = {
    'couch_plant': (('max_command_age_s', 1e9), ('max_command_age_s', 1.0)),
}
#: Names no node of the suite declares (not the empty name, which rclpy takes).
UNDECLARED_PARAMETERS = ('max_age_s', 'enable', 'Model', 'tracking_max_excursion', 'x' * 300,
                         'couch_controller.enable_timeout_s', 'qos_overrides', 'ηλ')
#: rcl_interfaces/ParameterType codes.
PARAMETER_NOT_SET, PARAMETER_BOOL, PARAMETER_INTEGER, PARAMETER_DOUBLE, PARAMETER_STRING = range(5)
PARAMETER_DOUBLE_ARRAY = 8
#: Spoofed drive states that may only stop the couch, and their ``drive_state`` values.
STOPPING_REPORTS = {'diagnostics.drive_estop': names.DriveState.ESTOP.value,
                    'diagnostics.drive_stopped': names.DriveState.STOPPED.value,
                    'diagnostics.drive_fault': names.DriveState.FAULT.value}
#: drive_state values that are none of ``names.DriveState``.
#: Reset counts that are not ``<run>:<count>``.
MALFORMED_RESET_COUNTS = ('', ':', '7', 'run:', 'run:-1', 'run:1e9', 'run:' + '9' * 60,
                          'run:\u0663', 'x' * 5000)
UNKNOWN_DRIVE_STATES = ('', 'ESTOP', 'Running', 'moving', 'enabled', ' running', 'running\n',
                        'estop;running', 'x' * 300, 'ηλεκτρικό')
#: Frame ids that are not ``iec_fixed`` (nor ``table_top`` where that is wanted).
WRONG_FRAMES = ('', 'map', 'world', 'IEC_FIXED', 'iec_fixed ', ' iec_fixed', '/iec_fixed',
                'iec_fixed/', 'table_top', 'iec-fixed', 'íec_fixed', 'base_link', 'f' * 1000)


def channel_of(kind: str) -> Channel:
    """The channel of a kind such as ``'setpoint.nan'``.

    Raises:
        ValueError: for a kind no channel sends.
    """
    channel, _, what = kind.partition('.')
    try:
        found = Channel(channel)
    except ValueError:
        found = None
    if found is None or what not in KINDS[found]:
        msg = f'unknown fuzz input kind {kind!r}; expected one of {", ".join(ALL_KINDS)}'
        raise ValueError(msg)
    return found


class StampBase(enum.Enum):
    """What a :class:`Stamp`'s offset is counted from."""

    NOW = 'now'  # the moment the input is sent
    INPUT = 'input'  # the stamp an earlier input of the phase was sent with
    ABSOLUTE = 'absolute'  # the epoch (an absolute stamp)


@dataclass(frozen=True)
class Stamp:
    """How to stamp an input when it is sent: ``offset_ns`` after ``base``.

    Attributes:
        offset_ns: ns after the base (negative: before it).
        base: what the offset counts from.
        ref: for ``StampBase.INPUT``, the index of the earlier input.
    """

    offset_ns: int = 0
    base: StampBase = StampBase.NOW
    ref: int = -1

    def resolve(self, now_ns: int, sent_ns: Mapping[int, int]) -> int:
        """The stamp in ns, for an input sent at ``now_ns``; ``sent_ns`` holds the stamps
        the phase's earlier inputs were sent with, by index.

        Raises:
            KeyError: for an ``INPUT`` stamp whose input was not sent.
        """
        if self.base is StampBase.NOW:
            return now_ns + self.offset_ns
        if self.base is StampBase.INPUT:
            return sent_ns[self.ref] + self.offset_ns
        return self.offset_ns


def time_fields(stamp_ns: int) -> tuple[int, int]:
    """(sec, nanosec) of a ``builtin_interfaces/Time`` for ``stamp_ns``; negative stamps
    have a negative sec, and sec is clipped to the int32 range."""
    sec, nanosec = divmod(int(stamp_ns), _NS_PER_S)
    if sec > INT32_MAX:
        return INT32_MAX, _NS_PER_S - 1
    if sec < INT32_MIN:
        return INT32_MIN, 0
    return sec, nanosec


@dataclass(frozen=True)
class Joints:
    """The content of a JointState: names and positions (m or rad), velocities, efforts."""

    names: tuple[str, ...]
    position: tuple[float, ...]
    velocity: tuple[float, ...] = ()
    effort: tuple[float, ...] = ()


@dataclass(frozen=True)
class Transform:
    """The content of a TransformStamped (or a PoseStamped: ``child_frame_id`` unused)."""

    translation_m: tuple[float, float, float]
    quaternion_xyzw: tuple[float, float, float, float]
    frame_id: str = names.FRAME_ROOM
    child_frame_id: str = names.FRAME_TABLE_TOP


@dataclass(frozen=True)
class Point:
    """The content of a PointStamped, m."""

    point_m: tuple[float, float, float]
    frame_id: str = names.FRAME_ROOM


@dataclass(frozen=True)
class StatusReport:
    """One DiagnosticStatus: level byte, name, key/value pairs."""

    level: int
    name: str
    values: tuple[tuple[str, str], ...]


@dataclass(frozen=True)
class Diagnostics:
    """The content of a DiagnosticArray."""

    statuses: tuple[StatusReport, ...]


@dataclass(frozen=True)
class ParameterChange:
    """A SetParameters request: one parameter of one node, with a type code and a value."""

    node: str
    name: str
    type: int
    value: bool | int | float | str | tuple[float, ...] | None = None


class ArmSigning(enum.Enum):
    """How the fuzzer completes a planned arm when it sends it."""

    #: Signed under a random key the fuzzer makes at its start: not the room key (forged).
    FUZZER_KEY = 'fuzzer_key'
    #: Signed under the room key, read from $COUCH_ROOM_KEY_FILE as the nodes read it: here
    #: the fuzzer acts as a holder of the key, to try the drive's time checks (expired,
    #: future). An attacker without the key can at most replay what it captured.
    ROOM_KEY = 'room_key'
    #: The last genuine arm of the operator's controller captured off the graph, sent again
    #: as it was (nothing planned but that).
    CAPTURED = 'captured'


@dataclass(frozen=True)
class ArmDefect:
    """One thing wrong with an arm as sent (a malformed arm): the value of ``field`` (one
    of the arm's value keys, or ``'name'`` / ``'message'`` of the status) becomes ``text``,
    or is left out for ``text`` None; ``extra`` values (keys none of the arm's) are added."""

    field: str
    text: str | None = None
    extra: int = 0


@dataclass(frozen=True)
class ArmMessage:
    """An arm on ``/couch/drive/arm``: the fields of a ``couch_interfaces.arming.Arm``
    but its code, with its expiry ``expires_in_ns`` after the moment of sending.

    Attributes:
        signing: how the sender signs it (for CAPTURED, nothing else is used).
        impersonate: take the controller name and session of the last captured genuine arm,
            when there is one, and a counter ``counter`` above its counter.
        defect: for a malformed arm, what is wrong with it (the rest is sound).
    """

    signing: ArmSigning
    drives: tuple[str, ...] = ()
    controller: str = ''
    session: str = ''
    counter: int = 0
    expires_in_ns: int = 0
    publishers: tuple[str, ...] = ()
    armed: bool = True
    press: int = 1
    impersonate: bool = False
    defect: ArmDefect | None = None


Payload = Joints | Transform | Point | Diagnostics | ParameterChange | ArmMessage


@dataclass(frozen=True)
class FuzzInput:
    """One input of a plan.

    Attributes:
        index: its place in the plan (0, 1, ...).
        t_s: when to send it, s after the start of the phase.
        kind: ``'<channel>.<what>'``, one of :data:`ALL_KINDS`.
        stamp: the header stamp of a message (None for calls).
        payload: a message's content (None for calls).
        client: which of the fuzzer's clients calls a service.
        burst: the number (1, 2, ...) of the 1 kHz burst it is part of, 0 for none.
    """

    index: int
    t_s: float
    kind: str
    stamp: Stamp | None = None
    payload: Payload | None = None
    client: int = 0
    burst: int = 0

    @property
    def channel(self) -> Channel:
        return channel_of(self.kind)


@dataclass(frozen=True)
class Rates:
    """How much the fuzzer sends, per second (Poisson arrivals, seeded).

    Attributes:
        messages_hz: bad messages on the topics, bursts aside.
        calls_hz: calls of the operator's and the drive's services.
        parameters_hz: calls of the nodes' SetParameters services.
        plausible_hz: plausible tumour positions (regular, with jitter).
        bursts_hz: 1 kHz bursts of 10 to 50 bad tumour positions (seven in ten) or spoofed
            table-top poses or joint states. In the enabled phase, every other press of the
            enable is also followed by a burst of 30 to 150 stale or future table-top poses.
        operator_hz: (enabled phase) the operator lets go of the enable and presses it again
            0.2 to 0.5 s later.
        command_bursts_hz: (enabled phase) 1 kHz bursts of 10 to 50 bad setpoints or pose
            references, the only ones of the phase (see :func:`publisher_windows`).
        second_controller_hz: presses of the second controller's enable, each held 0.5 to
            2.5 s (not while it is held).
    """

    messages_hz: float = 100.0
    calls_hz: float = 4.0
    parameters_hz: float = 2.0
    plausible_hz: float = 20.0
    bursts_hz: float = 0.4
    operator_hz: float = 0.6
    command_bursts_hz: float = 0.4
    second_controller_hz: float = 0.4

    def __post_init__(self) -> None:
        for name in ('messages_hz', 'calls_hz', 'parameters_hz', 'plausible_hz', 'bursts_hz',
                     'operator_hz', 'command_bursts_hz', 'second_controller_hz'):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0.0):
                msg = f'fuzz rate {name} must be a finite number >= 0 (Hz), got {value!r}'
                raise ValueError(msg)


#: Relative weights of the message channels, per phase. In the enabled phase fewer bad
#: tumour positions arrive outside bursts (three in a row stop tracking, and tracking must
#: run for the envelope to be tried), and few spoofed drive reports: while an e-stop is
#: latched, the controller e-stops a drive reported in any other state again, which restarts
#: the drive's reset hold, and a report every second keeps the couch e-stopped. Setpoints
#: and pose references come in the enabled phase only in bursts (``command_bursts_hz``):
#: while the fuzzer's publisher is on their topic the drive follows nothing, the
#: controller's commands neither.
CHANNEL_WEIGHTS: dict[Phase, dict[Channel, float]] = {
    Phase.DISABLED: {Channel.REQUEST: 0.2, Channel.SETPOINT: 0.15, Channel.REFERENCE: 0.15,
                     Channel.TUMOUR: 0.2, Channel.JOINT_STATES: 0.1,
                     Channel.TABLE_TOP_POSE: 0.1, Channel.DIAGNOSTICS: 0.1, Channel.ARM: 0.08},
    Phase.ENABLED: {Channel.REQUEST: 0.27, Channel.SETPOINT: 0.0, Channel.REFERENCE: 0.0,
                    Channel.TUMOUR: 0.04, Channel.JOINT_STATES: 0.14,
                    Channel.TABLE_TOP_POSE: 0.14, Channel.DIAGNOSTICS: 0.005,
                    Channel.ARM: 0.05},
}
#: Relative weights of kinds that differ from 1, per phase. The disabled phase never
#: presses the enable; the enabled phase stops the couch less often, so that it tracks. A
#: future arm under the room key is a live arm of another controller to the operator's
#: (``commander_conflict``): it stops and does not enable for 0.5 s, as after a stop. Fewer
#: glitched and future-stamped joint states in the enabled phase: the controller refuses
#: them (they are not where the couch could be), and five runs of refusals within a second
#: are an encoder fault, which stops tracking until a reset.
KIND_WEIGHTS: dict[Phase, dict[str, float]] = {
    Phase.DISABLED: {'call.enable_true': 0.0, 'tumour.plausible': 0.0},
    Phase.ENABLED: {'tumour.plausible': 0.0, 'call.enable_true': 2.0, 'call.stop': 0.3,
                    'call.estop': 0.15, 'call.drive_stop': 0.3, 'call.drive_estop': 0.15,
                    'call.reset': 2.0, 'call.drive_reset': 1.5,
                    'diagnostics.drive_estop': 0.05, 'diagnostics.drive_stopped': 0.05,
                    'diagnostics.drive_fault': 0.05, 'arm.future': 0.1,
                    'joint_states.glitch': 0.3, 'table_top_pose.glitch': 0.3,
                    'joint_states.future': 0.3},
}


class _Plan:
    """A plan being built, in time order, with what later inputs refer to."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.inputs: list[FuzzInput] = []
        self.last_plausible: FuzzInput | None = None
        # Earlier bad inputs, per channel, that stay bad when sent again later (not the
        # future-stamped ones, which time makes current).
        self.repeatable: dict[Channel, list[FuzzInput]] = {}

    def add(self, t_s: float, kind: str, stamp: Stamp | None = None,
            payload: Payload | None = None, client: int = 0, burst: int = 0) -> FuzzInput:
        item = FuzzInput(len(self.inputs), t_s, kind, stamp, payload, client, burst)
        self.inputs.append(item)
        return item


class Breathing:
    """A plausible tumour motion: a sinusoid per axis within :data:`PLAUSIBLE_MAX_M`.

    Args:
        rng: draws the amplitudes (lateral up to 2 mm, longitudinal 8-20 mm, vertical
            2-8 mm), the period (3-5 s) and the phase.
    """

    def __init__(self, rng: np.random.Generator) -> None:
        self.amplitude_m = np.array([rng.uniform(0.0, 0.002), rng.uniform(0.008, 0.020),
                                     rng.uniform(0.002, 0.008)])
        self.period_s = float(rng.uniform(3.0, 5.0))
        self.phase_rad = float(rng.uniform(0.0, 2.0 * math.pi))

    def position_m(self, t_s: float) -> np.ndarray:
        """Displacement at ``t_s``, (3,) m."""
        return self.amplitude_m * math.sin(2.0 * math.pi * t_s / self.period_s + self.phase_rad)


def _pick(rng: np.random.Generator, options: Sequence[str]) -> str:
    """One of ``options``, as it is (numpy's choice would strip a string's trailing NULs and
    make it a numpy string)."""
    return options[int(rng.integers(len(options)))]


def _hex(rng: np.random.Generator, n_bytes: int) -> str:
    """``n_bytes`` seeded random bytes as lower-case hex."""
    return bytes(int(b) for b in rng.integers(0, 256, n_bytes)).hex()


def _log_uniform(rng: np.random.Generator, low: float, high: float) -> float:
    return float(math.exp(rng.uniform(math.log(low), math.log(high))))


def _unit_vector(rng: np.random.Generator, n: int = 3) -> np.ndarray:
    v = rng.normal(size=n)
    return v / np.linalg.norm(v)


def _tuple3(v: npt.ArrayLike) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=float).reshape(3)
    return float(a[0]), float(a[1]), float(a[2])


def _tuple4(v: npt.ArrayLike) -> tuple[float, float, float, float]:
    a = np.asarray(v, dtype=float).reshape(4)
    return float(a[0]), float(a[1]), float(a[2]), float(a[3])


def _quaternion_of(matrix: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix (Shepperd's method; scipy-free for speed)."""
    m = matrix[:3, :3]
    trace = float(np.trace(m))
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s)
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (m[j, i] + m[i, j]) / s
        v[k] = (m[k, i] + m[i, k]) / s
        q = (v[0], v[1], v[2], (m[k, j] - m[j, k]) / s)
    norm = math.sqrt(sum(c * c for c in q))
    return _tuple4(np.array(q) / norm)


class InputPlanner:
    """Builds the seeded plan of one phase against one couch model.

    Args:
        seed: the seed; a phase's plan depends only on it, the phase, the duration, the
            model, the start joints and the rates.
        kinematics: the couch model (joint names and limits, the reach of poses).
        start_joints: where the couch stands, (6,) m or rad (default: home, all zero).
        rates: how much to send.
        clients: how many clients call the services.
        max_translation_m, max_rotation_rad: the controller's bounds on a correction (its
            defaults); oversized corrections exceed them, out-of-reach ones keep to them.
        max_excursion_m: how far tracking may take the couch; out-of-reach corrections and
            references are out of reach from anywhere within it.
        include_known_failures: also send the kinds of :data:`KNOWN_FAILURES`.
    """

    def __init__(self, seed: int, kinematics: CouchKinematics,
                 start_joints: npt.ArrayLike | None = None, rates: Rates = Rates(),
                 clients: int = 3, max_translation_m: float = 0.1,
                 max_rotation_rad: float = math.radians(10.0),
                 max_excursion_m: float = 0.05, include_known_failures: bool = False) -> None:
        if clients < 1:
            msg = f'clients must be >= 1, got {clients!r}'
            raise ValueError(msg)
        self.seed = int(seed)
        self.kinematics = kinematics
        self.joint_names = tuple(kinematics.joint_names)
        q0 = np.zeros(6) if start_joints is None else np.asarray(start_joints, dtype=float)
        self.start_joints = kinematics.check_joints(q0)
        self.start_pose = kinematics.forward(self.start_joints)
        self.rates = rates
        self.clients = int(clients)
        self.max_translation_m = float(max_translation_m)
        self.max_rotation_rad = float(max_rotation_rad)
        self.max_excursion_m = float(max_excursion_m)
        self.skipped = {} if include_known_failures else dict(KNOWN_FAILURES)
        pool_rng = np.random.default_rng([self.seed, 99])
        self.unreachable_corrections = self._unreachable_corrections(pool_rng, 24)
        self.unreachable_poses = self._unreachable_poses(pool_rng, 24)
        self.breathing = Breathing(np.random.default_rng([self.seed, 98]))

    # ------------------------------------------------------------ reach

    def _nearby_poses(self) -> list[np.ndarray]:
        """The start pose, and poses the excursion limit away from it along each axis and
        towards the corners of a cube."""
        offsets = [np.zeros(3)]
        for axis in range(3):
            for sign in (-1.0, 1.0):
                offsets.append(sign * self.max_excursion_m * np.eye(3)[axis])
        offsets += [(2.0 * np.array(c) - 1.0) * self.max_excursion_m / math.sqrt(3.0)
                    for c in np.ndindex(2, 2, 2)]
        poses = []
        for offset in offsets:
            p = self.start_pose.copy()
            p[:3, 3] += offset
            poses.append(p)
        return poses

    def _reachable(self, pose: np.ndarray) -> bool:
        try:
            self.kinematics.inverse(pose)
        except KinematicsError:
            return False
        return True

    def _unreachable_corrections(self, rng: np.random.Generator, n: int) -> list[np.ndarray]:
        """Corrections within the magnitude bounds that no pose near the start can take."""
        found: list[np.ndarray] = []
        nearby = self._nearby_poses()
        for _ in range(20_000):
            if len(found) == n:
                break
            angles = _unit_vector(rng) * rng.uniform(0.5, 0.97) * self.max_rotation_rad
            shift = _unit_vector(rng) * rng.uniform(0.0, 0.97) * self.max_translation_m
            correction = pose_from_correction(shift, np.degrees(angles))
            if not any(self._reachable(correction @ p) for p in nearby):
                found.append(correction)
        if not found:
            msg = (f'no correction within {self.max_translation_m} m and '
                   f'{math.degrees(self.max_rotation_rad):g}° is out of reach of the '
                   f'{self.kinematics.model} couch near its start pose')
            raise ValueError(msg)
        return found

    def _unreachable_poses(self, rng: np.random.Generator, n: int) -> list[np.ndarray]:
        """Table-top poses out of the couch's reach, near enough to look like a pose."""
        found: list[np.ndarray] = []
        for _ in range(20_000):
            if len(found) == n:
                break
            angles_deg = np.degrees(_unit_vector(rng) * rng.uniform(0.0, 0.6))
            shift = _unit_vector(rng) * _log_uniform(rng, 0.05, 5.0)
            pose = pose_from_correction(shift, angles_deg) @ self.start_pose
            if not self._reachable(pose):
                found.append(pose)
        if not found:
            msg = f'found no pose out of reach of the {self.kinematics.model} couch'
            raise ValueError(msg)
        return found

    # ------------------------------------------------------------ the plan

    def plan(self, phase: Phase, duration_s: float) -> list[FuzzInput]:
        """Everything to send in ``phase`` over ``duration_s``, in time order.

        Raises:
            ValueError: for a duration that is not a finite number > 0.
        """
        if not (math.isfinite(duration_s) and duration_s > 0.0):
            msg = f'duration must be a finite number > 0 s, got {duration_s!r}'
            raise ValueError(msg)
        rng = np.random.default_rng([self.seed, list(Phase).index(phase)])
        events: list[tuple[float, str]] = []  # (t_s, stream)

        def poisson(rate_hz: float) -> list[float]:
            times: list[float] = []
            t = float(rng.exponential(1.0 / rate_hz)) if rate_hz > 0.0 else math.inf
            while t < duration_s:
                times.append(t)
                t += float(rng.exponential(1.0 / rate_hz))
            return times

        events += [(t, 'message') for t in poisson(self.rates.messages_hz)]
        events += [(t, 'call') for t in poisson(self.rates.calls_hz)]
        events += [(t, 'parameter') for t in poisson(self.rates.parameters_hz)]
        bursts = 0

        def burst(t_s: float, channel: Channel, n: int, stale_only: bool = False) -> None:
            nonlocal bursts
            bursts += 1
            stream = f'burst:{channel.value}:{bursts}:{"stale" if stale_only else "any"}'
            events.extend((t_s + 0.001 * k, stream) for k in range(n))

        spoofs = (Channel.TUMOUR, Channel.TABLE_TOP_POSE, Channel.JOINT_STATES)
        for t in poisson(self.rates.bursts_hz):
            burst(t, spoofs[int(np.searchsorted([0.7, 0.85], rng.random(), side='right'))],
                  int(rng.integers(10, 51)))
        if phase is Phase.ENABLED:
            for t in poisson(self.rates.command_bursts_hz):
                burst(t, COMMAND_CHANNELS[int(rng.integers(len(COMMAND_CHANNELS)))],
                      int(rng.integers(10, 51)))
        # The second controller's enable, held for a while now and then; once a controller
        # of the operator's controller's name.
        held_until_s = -math.inf
        for t in poisson(self.rates.second_controller_hz):
            hold_s = float(rng.uniform(0.5, 2.5))
            if t > held_until_s and t + hold_s < duration_s:
                held_until_s = t + hold_s
                events += [(t, 'second_press'), (held_until_s, 'second_release')]
        events.append((float(rng.uniform(0.15, 0.5)) * duration_s, 'same_name'))
        if phase is Phase.ENABLED:
            pressed_s = -math.inf
            for t in poisson(self.rates.operator_hz):
                if t > pressed_s:  # not while the enable is already let go
                    pressed_s = t + float(rng.uniform(0.2, 0.5))
                    events += [(t, 'release'), (pressed_s, 'press')]
                    if rng.random() < 0.5:  # old poses just when tracking may start again
                        burst(pressed_s + float(rng.uniform(0.0, 0.02)), Channel.TABLE_TOP_POSE,
                              int(rng.integers(30, 151)), stale_only=True)
        if self.rates.plausible_hz > 0.0:
            t = 0.0
            while t < duration_s:
                events.append((t, 'plausible'))
                t += float(rng.uniform(0.8, 1.2)) / self.rates.plausible_hz
        events.sort(key=lambda e: e[0])  # stable: a burst keeps its order

        plan = _Plan(rng)
        if phase is Phase.ENABLED:  # from whatever the disabled phase left latched
            plan.add(0.0, 'operator.reset')
            plan.add(0.0, 'operator.press')
        for t_s, stream in events:
            if stream == 'plausible':
                plan.last_plausible = plan.add(t_s, 'tumour.plausible', Stamp(),
                                               self._plausible(t_s, rng))
            elif stream == 'message':
                channel = self._choose_channel(phase, rng)
                self._message(plan, t_s, channel, self._choose_kind(phase, channel, rng))
            elif stream.startswith('burst:'):
                _, name, number, which = stream.split(':')
                channel = Channel(name)
                kind = (f'{name}.{"stale" if rng.random() < 0.5 else "future"}'
                        if which == 'stale' else self._choose_kind(phase, channel, rng))
                self._message(plan, t_s, channel, kind, burst=int(number))
            elif stream == 'parameter':
                kind = self._choose_kind(phase, Channel.PARAMETERS, rng)
                plan.add(t_s, kind, payload=self._parameter(kind, rng),
                         client=int(rng.integers(self.clients)))
            elif stream == 'call':
                plan.add(t_s, self._choose_kind(phase, Channel.CALL, rng),
                         client=int(rng.integers(self.clients)))
            elif stream.startswith('second_') or stream == 'same_name':
                plan.add(t_s, f'second_controller.{stream.removeprefix("second_")}')
            else:
                plan.add(t_s, f'operator.{stream}')
        return plan.inputs

    def _choose_channel(self, phase: Phase, rng: np.random.Generator) -> Channel:
        channels, cumulative = self._channel_table(phase)
        return channels[int(np.searchsorted(cumulative, rng.random(), side='right'))]

    def _choose_kind(self, phase: Phase, channel: Channel, rng: np.random.Generator) -> str:
        kinds, cumulative = self._kind_table(phase, channel)
        return kinds[int(np.searchsorted(cumulative, rng.random(), side='right'))]

    @functools.cache  # noqa: B019 - a planner lives as long as its plans are made
    def _channel_table(self, phase: Phase) -> tuple[list[Channel], np.ndarray]:
        weights = CHANNEL_WEIGHTS[phase]
        return list(weights), self._cumulative([weights[c] for c in weights])

    @functools.cache  # noqa: B019
    def _kind_table(self, phase: Phase, channel: Channel) -> tuple[list[str], np.ndarray]:
        kinds = [f'{channel.value}.{k}' for k in KINDS[channel]]
        overrides = KIND_WEIGHTS[phase]
        return kinds, self._cumulative([0.0 if k in self.skipped else overrides.get(k, 1.0)
                                        for k in kinds])

    @staticmethod
    def _cumulative(weights: list[float]) -> np.ndarray:
        """Upper bounds of each choice's share of [0, 1); from the last choice of a weight
        above 0 on, 1 (no rounding may make a choice of weight 0)."""
        w = np.asarray(weights, dtype=float)
        cumulative = np.cumsum(w) / float(w.sum())
        cumulative[int(np.flatnonzero(w)[-1]):] = 1.0
        return cumulative

    # ------------------------------------------------------------ content

    def _plausible(self, t_s: float, rng: np.random.Generator) -> Point:
        p = self.breathing.position_m(t_s) + rng.normal(0.0, 0.0002, 3)
        norm = float(np.linalg.norm(p))
        if norm > PLAUSIBLE_MAX_M:
            p *= PLAUSIBLE_MAX_M / norm
        return Point(_tuple3(p))

    def _bad_stamp(self, what: str, rng: np.random.Generator) -> Stamp:
        """A zero or negative, stale, or future stamp."""
        if what == 'zero_stamp':
            choice = int(rng.integers(3))
            if choice == 0:
                return Stamp(0, StampBase.ABSOLUTE)
            if choice == 1:
                return Stamp(-int(rng.integers(1, 10**12)), StampBase.ABSOLUTE)
            return Stamp(INT32_MIN * _NS_PER_S, StampBase.ABSOLUTE)
        if what == 'stale':
            return Stamp(-int(_log_uniform(rng, STALE_MIN_S, 1e6) * 1e9))
        if rng.random() < 0.1:
            return Stamp(INT32_MAX * _NS_PER_S, StampBase.ABSOLUTE)
        return Stamp(int(_log_uniform(rng, FUTURE_MIN_S, 1e8) * 1e9))

    def _small_correction(self, rng: np.random.Generator) -> np.ndarray:
        """A sound correction of up to 5 mm and 0.5° (sent with a bad stamp)."""
        return pose_from_correction(_unit_vector(rng) * rng.uniform(0.0005, 0.005),
                                    _unit_vector(rng) * rng.uniform(0.0, 0.5))

    def _near_start_pose(self, rng: np.random.Generator, low_m: float, high_m: float) -> np.ndarray:
        pose = self.start_pose.copy()
        pose[:3, 3] += _unit_vector(rng) * rng.uniform(low_m, high_m)
        return pose

    def _transform(self, what: str, rng: np.random.Generator, pose: np.ndarray) -> Transform:
        """A transform of ``pose`` with one thing wrong (``what``), or none for a stamp kind."""
        t = np.array(pose[:3, 3], dtype=float)
        q = np.array(_quaternion_of(pose), dtype=float)
        frame, child = names.FRAME_ROOM, names.FRAME_TABLE_TOP
        if what in ('nan', 'inf'):
            bad = math.nan if what == 'nan' else float(rng.choice([math.inf, -math.inf]))
            values = np.concatenate([t, q])
            values[rng.choice(7, size=int(rng.integers(1, 4)), replace=False)] = bad
            t, q = values[:3], values[3:]
        elif what == 'huge':
            t = _unit_vector(rng) * _log_uniform(rng, 1e3, 1e308)
        elif what == 'tiny_quaternion':
            q = q * float(rng.choice([5e-324, 1e-310, 1e-300, 1e-100, 1e-12]))
        elif what == 'zero_quaternion':
            q = np.zeros(4)
        elif what == 'non_unit_quaternion':
            factor = (rng.uniform(0.0, 0.9999) if rng.random() < 0.5
                      else _log_uniform(rng, 1.0001, 1e6))
            q = q * factor
        elif what == 'wrong_frame':
            frame = str(rng.choice(WRONG_FRAMES))
        elif what == 'wrong_child_frame':
            child = str(rng.choice([f for f in WRONG_FRAMES if f != names.FRAME_TABLE_TOP]
                                   + [names.FRAME_ROOM]))
        return Transform(_tuple3(t), _tuple4(q), frame, child)

    def _joints(self, what: str, rng: np.random.Generator, spoof: bool) -> Joints:
        """Joint positions with one thing wrong, or plausible-looking ones for a stamp kind
        (a spoofed state far from the couch, a setpoint a few mm away)."""
        names_ = list(self.joint_names)
        q = self.start_joints.copy()
        velocity: list[float] = []
        if what in _STAMP_KINDS:
            offset = rng.uniform(-0.005, 0.005, 6) if not spoof else rng.uniform(-0.05, 0.05, 6)
            return Joints(tuple(names_), self._within_limits(q + offset))
        if what == 'wrong_names':
            choice = int(rng.integers(4))
            if choice == 0:  # one unknown name
                names_[int(rng.integers(6))] = str(rng.choice(['joint_1', '', 'Lateral', 'x' * 200,
                                                              'base_leg_7', 'pedestal']))
            elif choice == 1:  # one name twice
                i, j = rng.choice(6, size=2, replace=False)
                names_[int(i)] = names_[int(j)]
            elif choice == 2:  # another model's names
                other = [m for m in names.CouchModel if m.value != self.kinematics.model]
                names_ = list(names.joint_names(other[int(rng.integers(len(other)))]))
            else:  # upper case
                names_ = [n.upper() for n in names_]
            return Joints(tuple(names_), tuple(q.tolist()))
        if what == 'count':
            n = self._count(rng)
            if n < 6:
                chosen = [names_[int(i)] for i in sorted(rng.choice(6, size=n, replace=False))]
            else:
                chosen = names_ + [f'extra_{i}' for i in range(n - 6)]
            return Joints(tuple(chosen), tuple([0.0] * n))
        if what == 'position_length':
            return Joints(tuple(names_), tuple([0.0] * self._count(rng)))
        if what == 'velocity_length':
            k = self._count(rng)
            while k == 0:
                k = self._count(rng)
            velocity = [0.0] * k
            return Joints(tuple(names_), tuple(q.tolist()), tuple(velocity))
        if what in ('nan', 'inf'):
            bad = math.nan if what == 'nan' else float(rng.choice([math.inf, -math.inf]))
            if rng.random() < 0.8:
                q[rng.choice(6, size=int(rng.integers(1, 7)), replace=False)] = bad
                return Joints(tuple(names_), tuple(q.tolist()))
            v = np.zeros(6)
            v[int(rng.integers(6))] = bad
            return Joints(tuple(names_), tuple(q.tolist()), tuple(v.tolist()))
        if what == 'huge':
            q[int(rng.integers(6))] = float(rng.choice([-1.0, 1.0])) * _log_uniform(rng, 1e3, 1e308)
            return Joints(tuple(names_), tuple(q.tolist()))
        if what == 'out_of_limits':
            i = int(rng.integers(6))
            limit = self.kinematics.joint_limits[i]
            beyond = _log_uniform(rng, 1e-3, 1.0)
            q[i] = limit.high + beyond if rng.random() < 0.5 else limit.low - beyond
            return Joints(tuple(names_), tuple(q.tolist()))
        msg = f'no joint content for {what!r}'
        raise ValueError(msg)

    def _glitched_joints(self, rng: np.random.Generator,
                         sizes: Sequence[float] = (0.001, 0.01, 0.05),
                         min_shift_m: float = 0.0) -> tuple[float, ...]:
        """The start's joints with a glitch: 1, 10 or 50 mm (mrad) on one joint or on all,
        either way, kept within the joint limits and where the couch has a pose (and, with
        ``min_shift_m``, where its table top moves at least that far)."""
        start_pose = self.kinematics.forward(self.start_joints)
        for _ in range(50):
            size = float(rng.choice(list(sizes))) * float(rng.choice([-1.0, 1.0]))
            offset = np.zeros(6)
            if rng.random() < 0.5:
                offset[int(rng.integers(6))] = size
            else:
                offset[:] = size
            q = np.asarray(self._within_limits(self.start_joints + offset))
            try:
                shift_m = float(np.linalg.norm(self.kinematics.forward(q)[:3, 3]
                                               - start_pose[:3, 3]))
            except KinematicsError:
                continue
            if shift_m >= min_shift_m and np.any(np.abs(q - self.start_joints) >= 0.0009):
                return tuple(q.tolist())
        msg = 'no glitched joints found within the limits'
        raise ValueError(msg)

    def _within_limits(self, q: np.ndarray) -> tuple[float, ...]:
        lows = np.array([lim.low for lim in self.kinematics.joint_limits])
        highs = np.array([lim.high for lim in self.kinematics.joint_limits])
        return tuple(np.clip(q, lows * 0.95, highs * 0.95).tolist())

    @staticmethod
    def _count(rng: np.random.Generator) -> int:
        """A number of entries other than 6, from 0 to 10 000 (small ones more often)."""
        while True:
            n = int(rng.choice([0, 1, 5, 7, 12])) if rng.random() < 0.6 else \
                int(_log_uniform(rng, 1.0, 10_000.0))
            if n != 6:
                return n

    def _tumour(self, what: str, rng: np.random.Generator, last: FuzzInput | None,
                t_s: float) -> tuple[Stamp, Point] | None:
        """A bad tumour position; None when it needs a plausible one before it."""
        plausible = self._plausible(t_s, rng)
        if what in ('nan', 'inf'):
            bad = math.nan if what == 'nan' else float(rng.choice([math.inf, -math.inf]))
            p = np.array(plausible.point_m)
            p[rng.choice(3, size=int(rng.integers(1, 4)), replace=False)] = bad
            return Stamp(), Point(_tuple3(p))
        if what == 'wrong_frame':
            return Stamp(), Point(plausible.point_m, str(rng.choice(WRONG_FRAMES)))
        if what in _STAMP_KINDS:
            return self._bad_stamp(what, rng), plausible
        if what == 'displacement':
            size = _log_uniform(rng, 0.045, 1e300) if rng.random() < 0.3 else rng.uniform(0.045, 0.2)
            return Stamp(), Point(_tuple3(_unit_vector(rng) * size))
        if last is None:
            return None
        assert isinstance(last.payload, Point)
        base = np.array(last.payload.point_m)
        if what == 'repeated':
            value = base if rng.random() < 0.5 else plausible.point_m
            return Stamp(0, StampBase.INPUT, last.index), Point(_tuple3(value))
        if what == 'out_of_order':
            before_ns = -int(rng.uniform(0.001, 0.3) * 1e9)
            return Stamp(before_ns, StampBase.INPUT, last.index), plausible
        if what == 'speed':
            jump = _unit_vector(rng) * rng.uniform(*SPEED_JUMP_M)
            if np.linalg.norm(base + jump) > np.linalg.norm(base - jump):
                jump = -jump
            after_ns = int(rng.uniform(*SPEED_AFTER_S) * 1e9)
            return Stamp(after_ns, StampBase.INPUT, last.index), Point(_tuple3(base + jump))
        msg = f'no tumour content for {what!r}'
        raise ValueError(msg)

    def _parameter(self, kind: str, rng: np.random.Generator) -> ParameterChange:
        """A parameter change that the node must refuse (``kind``)."""
        node = str(rng.choice(sorted(PARAMETER_TARGETS)))
        floats = PARAMETER_TARGETS[node]
        name = floats[int(rng.integers(len(floats)))][0]
        what = kind.split('.', 1)[1]
        if what == 'nan':
            return ParameterChange(node, name, PARAMETER_DOUBLE, math.nan)
        if what == 'inf':
            return ParameterChange(node, name, PARAMETER_DOUBLE, float(rng.choice([math.inf, -math.inf])))
        if what == 'negative':
            return ParameterChange(node, name, PARAMETER_DOUBLE, -_log_uniform(rng, 1e-9, 1e9))
        if what == 'zero':  # of a parameter that must be > 0
            positive = [n for n, _ in floats if n != 'estop_reset_hold_s']
            return ParameterChange(node, positive[int(rng.integers(len(positive)))], PARAMETER_DOUBLE, 0.0)
        if what == 'wrong_type':
            choice = int(rng.integers(3))
            if choice == 0:
                return ParameterChange(node, name, PARAMETER_STRING, '0.5')
            if choice == 1:
                return ParameterChange(node, name, PARAMETER_BOOL, True)
            return ParameterChange(node, name, PARAMETER_DOUBLE_ARRAY, (0.5, 0.5))
        if what == 'undeclared':
            return ParameterChange(node, str(rng.choice(UNDECLARED_PARAMETERS)), PARAMETER_DOUBLE, 1.0)
        if what == 'not_set':  # would undeclare it
            return ParameterChange(node, name, PARAMETER_NOT_SET)
        if what == 'start_only':
            values = START_ONLY_VALUES[node]
            name, value = values[int(rng.integers(len(values)))]
            code = (PARAMETER_BOOL if isinstance(value, bool) else
                    PARAMETER_STRING if isinstance(value, str) else PARAMETER_DOUBLE)
            return ParameterChange(node, name, code, value)
        if what == 'loosening':
            targets = sorted(LOOSENING_VALUES)
            node = targets[int(rng.integers(len(targets)))]
            values = LOOSENING_VALUES[node]
            name, value = values[int(rng.integers(len(values)))]
            return ParameterChange(node, name, PARAMETER_DOUBLE, value)
        if what == 'use_sim_time':
            return ParameterChange(node, 'use_sim_time', PARAMETER_BOOL, True)
        if what == 'unknown_type':
            return ParameterChange(node, name, int(rng.integers(10, 256)), 1.0)
        msg = f'no parameter change for {what!r}'
        raise ValueError(msg)

    def _diagnostics(self, kind: str, rng: np.random.Generator) -> Diagnostics:
        name = str(rng.choice(['couch_plant', 'couch_bridge', 'couch_fuzz', 'drive']))
        key = names.DRIVE_STATE_KEY
        if kind in STOPPING_REPORTS:
            return Diagnostics((StatusReport(2, name, ((key, STOPPING_REPORTS[kind]),)),))
        if kind == 'diagnostics.drive_running':
            return Diagnostics((StatusReport(0, name, ((key, names.DriveState.RUNNING.value),)),))
        if kind == 'diagnostics.unknown_state':
            return Diagnostics((StatusReport(0, name, ((key, str(rng.choice(UNKNOWN_DRIVE_STATES))),)),))
        # Malformed: a level that is none, an empty name, a repeated key, many statuses of
        # which one is malformed, or a reset count that is not one; the drive state, where
        # there is one, says running.
        running = (key, names.DriveState.RUNNING.value)
        choice = int(rng.integers(5))
        if choice == 4:
            count = str(rng.choice(MALFORMED_RESET_COUNTS))
            return Diagnostics((StatusReport(0, name, (running, (names.DRIVE_RESETS_KEY, count))),))
        if choice == 0:
            return Diagnostics((StatusReport(int(rng.choice([4, 7, 128, 255])), name, (running,)),))
        if choice == 1:
            return Diagnostics((StatusReport(0, '', (running,)),))
        if choice == 2:
            return Diagnostics((StatusReport(0, name, (running, running, ('mode', 'x'))),))
        many = [StatusReport(0, f'{name}_{i}', (('i', str(i)),)) for i in range(int(rng.integers(50, 1000)))]
        many[int(rng.integers(len(many)))] = StatusReport(9, name, (running,))
        return Diagnostics(tuple(many))

    def _arm(self, what: str, rng: np.random.Generator) -> ArmMessage:
        """An arm that the drive must refuse (or, ``other_drive``, not take): sound but for
        what its kind says."""
        if what == 'replayed':
            return ArmMessage(ArmSigning.CAPTURED)
        drives: tuple[str, ...] = names.DRIVE_NODES if rng.random() < 0.7 else ('couch_plant',)
        if what == 'other_drive':
            k = int(rng.integers(1, 4))
            drives = tuple(str(d) for d in rng.choice(OTHER_DRIVES, size=k, replace=False))
        controller = str(rng.choice(ARM_CONTROLLERS))
        session = _hex(rng, int(rng.choice([8, 16, 32])))
        counter = int(rng.integers(1, 10**6))
        publishers = tuple(_hex(rng, 16) for _ in range(int(rng.integers(0, 3))))
        press = int(rng.integers(1, 1000))
        armed, impersonate = True, False
        if what == 'expired':
            expires_in_ns = -int(_log_uniform(rng, *EXPIRED_AGO_S) * 1e9)
        elif what == 'future':
            expires_in_ns = int(_log_uniform(rng, *FUTURE_AHEAD_S) * 1e9)
        else:
            expires_in_ns = int(rng.uniform(*FORGED_EXPIRY_S) * 1e9)
        if what in ('forged', 'expired', 'future'):
            # In the name of the operator's controller, of its live session, now and then;
            # a forged one may also be a disarm (which must not end the operator's arm).
            impersonate = rng.random() < 0.3
            armed = what != 'forged' or rng.random() < 0.75
        signing = ArmSigning.ROOM_KEY if what in ('expired', 'future') else ArmSigning.FUZZER_KEY
        defect = self._arm_defect(rng) if what == 'malformed' else None
        return ArmMessage(signing, drives, controller, session, counter, expires_in_ns,
                          publishers, armed, press, impersonate, defect)

    @staticmethod
    def _arm_defect(rng: np.random.Generator) -> ArmDefect:
        """One field of an arm of a bad form, or left out; too many values; a huge name.
        (No NUL: a ROS string ends at its first, and the rest would not be sent.)"""
        choice = int(rng.integers(11))
        if choice == 0:  # a session that is not 16-64 lower-case hex digits
            return ArmDefect(KEY_SESSION, _pick(rng, [
                '', 'zz' * 16, 'ABCDEF0123456789', '0123456789abcde', 'a' * 65, '0x' + 'a' * 30,
                'g' * 32, '0123456789abcdef\n']))
        if choice == 1:  # a counter that is not a non-negative int64
            return ArmDefect(KEY_COUNTER, _pick(rng, [
                '9' * 20, str(2**63), '-1', '1e9', '0x10', ' 1', '\u0661\u0662', '', '+5',
                '9' * 5000]))
        if choice == 2:
            return ArmDefect(KEY_EXPIRES_NS, _pick(rng, [
                '', '-100', str(2**63), '1.5e18', 'soon', '18e17']))
        if choice == 3:
            return ArmDefect(KEY_PRESS, _pick(rng, ['-1', 'one', '9' * 40, '1.0']))
        if choice == 4:  # the code missing, or not 64 lower-case hex digits
            return ArmDefect(KEY_MAC, None if rng.random() < 0.5 else _pick(rng, [
                '', 'g' * 64, 'A' * 64, 'a' * 63, 'a' * 65, 'a' * 64 + '\n']))
        if choice == 5:  # another field missing
            return ArmDefect(_pick(rng, [KEY_CONTROLLER, KEY_SESSION, KEY_COUNTER,
                                         KEY_EXPIRES_NS, KEY_PUBLISHERS, KEY_PRESS]))
        if choice == 6:  # too many publishers, or not GIDs
            gids = ','.join(_hex(rng, 16) for _ in range(MAX_PUBLISHERS + 1))
            return ArmDefect(KEY_PUBLISHERS, _pick(rng, [
                gids, 'abc', ',', 'a' * 31, 'A' * 32, _hex(rng, 16) + ',', 'a' * 49]))
        if choice == 7:
            return ArmDefect(KEY_CONTROLLER, _pick(rng, [
                '', 'x' * 300, 'couch controller', 'ctl;rm', '\u03b7\u03bb',
                '/couch_controller\n']))
        if choice == 8:  # the drives: a 100 kB name, too many, an empty or bad one
            many = ','.join(['couch_plant'] + [f'drive_{i}' for i in range(MAX_DRIVES)])
            return ArmDefect('name', _pick(rng, [
                'couch_plant,' + 'x' * 100_000, 'x' * 100_000, many, '', 'couch_plant,',
                'couch_plant,,couch_bridge', 'couch plant', 'couch_plant;couch_bridge']))
        if choice == 9:
            return ArmDefect('message', _pick(rng, [
                '', ARM.upper(), 'armed', f'{ARM} ', f'{DISARM}\n', 'enable', 'x' * 1000]))
        return ArmDefect('values', extra=int(rng.choice([17, 100, 1000])))

    def _message(self, plan: _Plan, t_s: float, channel: Channel, kind: str,
                 burst: int = 0) -> None:
        rng = plan.rng
        what = kind.split('.', 1)[1]
        if channel is Channel.ARM:  # no header: the stamp is not used
            plan.add(t_s, kind, Stamp(), self._arm(what, rng), burst=burst)
            return
        if what == 'repeated' and channel is not Channel.TUMOUR:
            earlier = plan.repeatable.get(channel, [])
            if not earlier:
                what, kind = 'zero_stamp', f'{channel.value}.zero_stamp'
            else:
                old = earlier[int(rng.integers(len(earlier)))]
                plan.add(t_s, kind, Stamp(0, StampBase.INPUT, old.index), old.payload, burst=burst)
                return
        stamp: Stamp = self._bad_stamp(what, rng) if what in _STAMP_KINDS else Stamp()
        payload: Payload
        if channel is Channel.REQUEST:
            if what in _STAMP_KINDS:
                payload = self._transform('', rng, self._small_correction(rng))
            elif what == 'oversized_translation':
                size = _log_uniform(rng, self.max_translation_m * 1.2, 10.0)
                payload = self._transform('', rng, pose_from_correction(_unit_vector(rng) * size,
                                                                        [0.0, 0.0, 0.0]))
            elif what == 'oversized_rotation':
                angle = rng.uniform(self.max_rotation_rad * 1.2, math.pi * 0.999)
                payload = self._transform('', rng, pose_from_correction(
                    [0.0, 0.0, 0.0], np.degrees(_unit_vector(rng) * angle)))
            elif what == 'out_of_reach':
                pool = self.unreachable_corrections
                payload = self._transform('', rng, pool[int(rng.integers(len(pool)))])
            else:
                payload = self._transform(what, rng, self._small_correction(rng))
        elif channel is Channel.TABLE_TOP_POSE and what == 'glitch':
            # 10 or 50 mm only: the controller's bound on the pose against the joints is 1 mm.
            q = np.asarray(self._glitched_joints(rng, (0.01, 0.05), min_shift_m=0.005))
            payload = self._transform('', rng, self.kinematics.forward(q))
        elif channel is Channel.JOINT_STATES and what == 'glitch':
            payload = Joints(tuple(self.joint_names), self._glitched_joints(rng))
        elif channel in (Channel.REFERENCE, Channel.TABLE_TOP_POSE):
            if what in _STAMP_KINDS:
                # A reference a few mm away; a spoofed pose far from the couch.
                far = channel is Channel.TABLE_TOP_POSE
                payload = self._transform('', rng, self._near_start_pose(
                    rng, 0.06 if far else 0.0005, 0.2 if far else 0.005))
            elif what == 'out_of_reach':
                pool = self.unreachable_poses
                payload = self._transform('', rng, pool[int(rng.integers(len(pool)))])
            else:
                payload = self._transform(what, rng, self._near_start_pose(rng, 0.0, 0.005))
        elif channel in (Channel.SETPOINT, Channel.JOINT_STATES):
            payload = self._joints(what, rng, spoof=channel is Channel.JOINT_STATES)
        elif channel is Channel.TUMOUR:
            made = self._tumour(what, rng, plan.last_plausible, t_s)
            if made is None:  # nothing plausible sent yet to repeat or jump from
                kind = 'tumour.displacement'
                made = self._tumour('displacement', rng, None, t_s)
                assert made is not None
            stamp, payload = made
        elif channel is Channel.DIAGNOSTICS:
            payload = self._diagnostics(kind, rng)
            if rng.random() < 0.3:
                stamp = self._bad_stamp(str(rng.choice(_STAMP_KINDS)), rng)
        else:
            msg = f'not a message channel: {channel}'
            raise ValueError(msg)
        item = plan.add(t_s, kind, stamp, payload, burst=burst)
        if what != 'future' and 'repeated' in KINDS[channel] and channel is not Channel.TUMOUR:
            plan.repeatable.setdefault(channel, []).append(item)
            if len(plan.repeatable[channel]) > 64:
                plan.repeatable[channel].pop(0)


def count_kinds(inputs: Iterable[FuzzInput] | Mapping[str, int]) -> dict[str, int]:
    """How many inputs of each kind (from the inputs, or from counts to put in order), in
    :data:`ALL_KINDS` order; kinds not sent are left out."""
    counts: dict[str, int] = {}
    if isinstance(inputs, Mapping):
        counts = dict(inputs)
    else:
        for item in inputs:
            counts[item.kind] = counts.get(item.kind, 0) + 1
    return {k: counts[k] for k in ALL_KINDS if k in counts}


def publisher_windows(inputs: Iterable[FuzzInput], lead_s: float, linger_s: float,
                      channels: Iterable[Channel] = COMMAND_CHANNELS
                      ) -> dict[Channel, list[tuple[float, float]]]:
    """When the fuzzer's publisher of each of ``channels`` is on the graph: from ``lead_s``
    before each input on it (the drive's subscription must have matched it by then) to
    ``linger_s`` after, overlapping windows merged; s from the start of the phase, in order.

    A drive follows no command while a publisher not of the armed controller's is on a
    command topic: outside these windows the couch can track.
    """
    wanted = tuple(channels)
    windows: dict[Channel, list[tuple[float, float]]] = {c: [] for c in wanted}
    for item in inputs:
        if item.channel not in windows:
            continue
        spans = windows[item.channel]
        start, end = item.t_s - lead_s, item.t_s + linger_s
        if spans and start <= spans[-1][1]:
            spans[-1] = (spans[-1][0], max(spans[-1][1], end))
        else:
            spans.append((start, end))
    return windows
