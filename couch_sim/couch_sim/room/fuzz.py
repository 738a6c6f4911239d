"""``couch_fuzz``: a standing adversarial fuzzer against a running couch stack.

    couch_fuzz [--start] [--model pps] [--seed 1] [--duration-s 30] [--rate-hz 100]
               [--phases disabled enabled] [--include-known-failures] [--json FILE]
               [--verbose]

Against the plant node and the controller on this ROS domain (started here with
``--start``, one process each, or already running), it plays a seeded plan of malformed
and implausible input (``couch_sim.room.fuzz_inputs``) on every topic and service the two
serve or subscribe to, for ``--duration-s`` per phase, while it watches the couch:

- **disabled**: the enable is never pressed. The couch (the plant's own joint states, not
  the spoofed ones this tool sends, which it tells apart by their exact stamps) must not
  move by more than ``--hold-m`` (1 µm) per joint, the controller must never leave its
  disabled, stopped, e-stop or fault states, and the plant must accept no command.
- **enabled**: the tool holds the enable (refreshed every 0.1 s, let go of and pressed now
  and then) and sends plausible tumour positions besides the bad input. The table top must
  stay within ``--max-excursion-m`` (the controller's ``tracking_max_excursion_m``, 50 mm)
  plus ``--margin-m`` (5 mm) of where it stood at the start of the phase, and the joints
  within the model's limits.

In both, the drive (the plant) must be armed by nobody but the operator's controller
(``couch_interfaces.arming``): never in the disabled phase, and it must refuse every arm
the tool sends (forged, expired, future, replayed, malformed; an arm of another drive it
must not take) and count it under its kind. With ``--start`` a second ``couch_controller``
runs beside them, named ``couch_controller_fuzz``, with a room key of its own and its
services and reports under ``/fuzz``; the tool presses its enable now and then, and the
drive must refuse its arms as forged. Once per phase a third one of the operator's
controller's own name is started: it must exit 2 (another node of that name) or refuse its
enable for the conflict. In the disabled phase the second controller's setpoints and pose
references go to the couch's own topics; in the enabled phase they are remapped away, as
is the tool's own command publisher between its bursts: the drive follows no command while
a publisher not of its armed controller's is on a command topic, and the couch must track
in the enabled phase (the plant must follow some command of the controller's).

In both, no bad correction request and no parameter change may be accepted, and no node
may die or stall: the started processes must run on with no Traceback or FATAL line in
their output (the same-name controller's refused start aside), the plant's joint states
must not pause for 2 s nor the controller's diagnostics for 5 s. An input that cannot be
sent is skipped and counted with why (``skipped``): a replay before any genuine arm was
captured, the second and same-name controllers' inputs when the stack was not started here.
The inputs known to make a node fail (``fuzz_inputs.KNOWN_FAILURES``) are left out unless
``--include-known-failures`` is given; the summary names them.

Attached to a running stack, the disabled phase needs that nobody else presses the enable
or commands the couch meanwhile (the tool would rightly report the motion).

It prints a JSON summary (inputs by kind and in all, the largest motion seen per phase,
what the nodes refused, pass or fail with the reasons) and exits 0 on pass, 1 on a
violation (each printed on stderr) and 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import secrets
import sys
import tempfile
import textwrap
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped, PoseStamped, TransformStamped
from rcl_interfaces.msg import Parameter, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger

from couch_interfaces import names, qos
from couch_interfaces.arming import ARM, Arm, ArmError, RoomKeyError, create_key, load_key
from couch_interfaces.conversions import (
    joint_state_from_msg,
    ns_from_time,
    pose_from_msg,
    status_from_msg,
)
from couch_interfaces.drive_arm import (
    MAX_ARM_VALUES,
    ROOM_KEY_VAR,
    arm_to_msg,
    read_room_key,
    room_key_path,
)
from couch_interfaces.environment import apply_suite_defaults, suite_environment
from couch_interfaces.errors import ContractError
from couch_interfaces.node_support import CouchNode, isolate_domain
from couch_interfaces.processes import NodeProcess, find_executable
from couch_kinematics.base import CouchKinematics
from couch_kinematics.models import load_model
from couch_kinematics.poses import pose_residual
from couch_sim.room.fuzz_inputs import (
    ARM_REFUSALS,
    COMMAND_CHANNELS,
    OPERATOR_CONTROLLER,
    PARAMETER_TARGETS,
    SAME_NAME_PREFIX,
    SECOND_CONTROLLER_NODE,
    SECOND_PREFIX,
    SERVICES,
    ArmMessage,
    ArmSigning,
    Channel,
    Diagnostics,
    FuzzInput,
    InputPlanner,
    Joints,
    ParameterChange,
    Phase,
    Point,
    Rates,
    Transform,
    count_kinds,
    publisher_windows,
    time_fields,
)

_SUMMARY = (
    'Sends seeded, randomized malformed and implausible input on every topic and service '
    'of the plant node and the controller (correction requests, setpoints, pose references,'
    ' tumour positions, spoofed joint states, table-top poses and drive reports, arms of '
    "the drive that it must refuse, the operator's and the drive's services from several "
    'clients) for --duration-s per phase, and checks that the couch holds within 1 µm '
    'while the enable is never pressed (disabled), stays within the tracking envelope while '
    "it is held (enabled), that nobody but the operator's controller arms the drive, and "
    'that no node dies. --start starts couch_plant and couch_controller itself, and a second '
    'controller with a room key of its own whose enable it presses. Prints a JSON summary; '
    'exit status 0 on pass, 1 on a violation, 2 for bad arguments.'
)
_EXAMPLE = 'couch_fuzz --start --model pps --seed 7 --duration-s 120'

EXIT_PASS = 0
EXIT_VIOLATION = 1
EXIT_USAGE = 2
#: The held enable is refreshed this often, s (the controller's timeout: 0.5 s by default,
#: 2 s in the stack --start starts).
ENABLE_PERIOD_S = 0.1
#: How long the watch goes on after a phase's last input, s (motion it caused still counts).
TAIL_S = 1.0
#: The longest pause of the plant's joint states and of the controller's diagnostics
#: (published every second) that is not a stalled node, s.
PLANT_GAP_S = 2.0
CONTROLLER_GAP_S = 5.0
#: Lines of a node's output that mean it failed.
FAILURE_MARKS = ('Traceback (most recent call last)', '[FATAL]')
#: Controller states in which motion may be commanded: never while the enable is not pressed.
MOVING_STATES = ('idle', 'moving', 'tracking')
STATUS_MOTION = names.STATUS_MOTION
STATUS_TUMOUR = names.STATUS_TUMOUR_INPUT
STATUS_PLANT = 'couch_plant'
#: The fuzzer's command publishers come on the graph this long before a burst of its
#: setpoints or references (the drive's subscription must have matched them) and go this
#: long after: s.
COMMAND_LEAD_S = 0.2
COMMAND_LINGER_S = 0.05
#: The tail goes on, past TAIL_S, until the plant has reported after the phase's last
#: input (its counts then hold every input), at most this long: s.
REPORT_WAIT_S = 5.0
#: Those reports are made this long after the last input at least, s.
REPORT_AFTER_S = 0.2
#: A controller of the operator's controller's name must have exited or refused its enable
#: within SAME_NAME_TIMEOUT_S of serving it, and exited or served it within
#: SAME_NAME_START_S of its start (on a loaded machine its imports alone once took most of
#: 20 s): s. Its enable is pressed once it reports the conflict, or
#: SAME_NAME_PRESS_AFTER_S after its service came up if it does not.
SAME_NAME_TIMEOUT_S = 20.0
SAME_NAME_START_S = 60.0
SAME_NAME_PRESS_AFTER_S = 3.0
#: What a controller of the same name says: the start refused, or the enable.
SAME_NAME_EXIT = 'another node of that name'
SAME_NAME_CONFLICT = f'nodes named {OPERATOR_CONTROLLER}'


# --------------------------------------------------------------------------- messages


def _time(stamp_ns: int) -> tuple[Time, int]:
    """The message stamp for ``stamp_ns`` and the stamp (ns) it reads back as."""
    sec, nanosec = time_fields(stamp_ns)
    return Time(sec=sec, nanosec=nanosec), sec * 1_000_000_000 + nanosec


def to_message(item: FuzzInput, stamp_ns: int) -> tuple[Any, int]:
    """The ROS message of a planned input stamped ``stamp_ns``, and its stamp as it reads back.

    Raises:
        ValueError: for an input that is not a message.
    """
    stamp, read_back = _time(stamp_ns)
    payload, channel = item.payload, item.channel
    msg: Any
    if isinstance(payload, Joints):
        msg = JointState()
        msg.name = list(payload.names)
        msg.position = list(payload.position)
        msg.velocity = list(payload.velocity)
        msg.effort = list(payload.effort)
    elif isinstance(payload, Transform) and channel is Channel.REQUEST:
        msg = TransformStamped()
        msg.header.frame_id = payload.frame_id
        msg.child_frame_id = payload.child_frame_id
        t, q = msg.transform.translation, msg.transform.rotation
        t.x, t.y, t.z = payload.translation_m
        q.x, q.y, q.z, q.w = payload.quaternion_xyzw
    elif isinstance(payload, Transform):
        msg = PoseStamped()
        msg.header.frame_id = payload.frame_id
        p, q = msg.pose.position, msg.pose.orientation
        p.x, p.y, p.z = payload.translation_m
        q.x, q.y, q.z, q.w = payload.quaternion_xyzw
    elif isinstance(payload, Point):
        msg = PointStamped()
        msg.header.frame_id = payload.frame_id
        msg.point.x, msg.point.y, msg.point.z = payload.point_m
    elif isinstance(payload, Diagnostics):
        msg = DiagnosticArray()
        for report in payload.statuses:
            status = DiagnosticStatus(level=bytes([report.level]), name=report.name,
                                      message='couch_fuzz', hardware_id='couch_fuzz')
            status.values = [KeyValue(key=k, value=v) for k, v in report.values]
            msg.status.append(status)
    else:
        msg = f'{item.kind} is not a message'
        raise ValueError(msg)
    msg.header.stamp = stamp
    return msg, read_back


def parameter_request(change: ParameterChange) -> SetParameters.Request:
    """The SetParameters request of a planned parameter change."""
    value = ParameterValue(type=change.type)
    v = change.value
    if isinstance(v, bool):
        value.bool_value = v
    elif isinstance(v, int):
        value.integer_value = v
    elif isinstance(v, float):
        value.double_value = v
    elif isinstance(v, str):
        value.string_value = v
    elif isinstance(v, tuple):
        value.double_array_value = list(v)
    return SetParameters.Request(parameters=[Parameter(name=change.name, value=value)])


def arm_message(planned: ArmMessage, now_ns: int, fuzzer_key: bytes, room_key: bytes | None,
                captured: tuple[Arm, DiagnosticStatus] | None) -> DiagnosticStatus | None:
    """The status on /couch/drive/arm of a planned arm sent at ``now_ns`` (system time), or
    None when it cannot be made: no arm captured yet to replay, or (signed under the room
    key) no room key.

    ``captured`` is the last genuine arm of the operator's controller seen on the graph, and
    its status as it came: a replay is that status again; an impersonating arm takes its
    controller and session, with a counter above its.
    """
    if planned.signing is ArmSigning.CAPTURED:
        return None if captured is None else captured[1]
    key = fuzzer_key if planned.signing is ArmSigning.FUZZER_KEY else room_key
    if key is None:
        return None
    controller, session, counter = planned.controller, planned.session, planned.counter
    if planned.impersonate and captured is not None:
        held = captured[0]
        controller, session, counter = held.controller, held.session, held.counter + counter
    arm = Arm(planned.drives, controller, session, counter, now_ns + planned.expires_in_ns,
              planned.publishers, planned.armed, planned.press).signed(key)
    msg = arm_to_msg(arm)
    defect = planned.defect
    if defect is None:
        return msg
    if defect.field == 'name':
        msg.name = defect.text or ''
    elif defect.field == 'message':
        msg.message = defect.text or ''
    elif defect.extra:
        msg.values = [*msg.values, *(KeyValue(key=f'extra_{i}', value='x')
                                     for i in range(defect.extra))]
    elif defect.text is None:
        msg.values = [kv for kv in msg.values if kv.key != defect.field]
    else:
        msg.values = [KeyValue(key=kv.key, value=defect.text if kv.key == defect.field
                               else kv.value) for kv in msg.values]
    return msg


def parse_arm(msg: DiagnosticStatus) -> Arm | None:
    """The arm a status on /couch/drive/arm carries, or None if it is malformed."""
    if len(msg.values) > MAX_ARM_VALUES:
        return None
    try:
        return Arm.parse(msg.name, msg.message, {kv.key: kv.value for kv in msg.values})
    except ArmError:
        return None


# --------------------------------------------------------------------------- watching


class OutputScanner:
    """Where a started node's output goes: kept when it shows a failure (with context).

    A file-like sink for ``NodeProcess(echo=...)``; with ``echo``, every line is passed on.
    """

    def __init__(self, echo: Any = None, context_lines: int = 25,
                 marks: Sequence[str] = FAILURE_MARKS) -> None:
        self.echo = echo
        self.marks = tuple(marks)
        self.failures: list[list[str]] = []
        self.lines = 0
        self._before: collections.deque[str] = collections.deque(maxlen=3)
        self._open: list[str] | None = None
        self._left = 0
        self._context = context_lines
        self._lock = threading.Lock()

    def write(self, text: str) -> int:
        with self._lock:
            for line in text.splitlines():
                self.lines += 1
                if self._open is not None and self._left > 0:
                    self._open.append(line)
                    self._left -= 1
                elif any(mark in line for mark in self.marks):
                    self._open = [*self._before, line]
                    self._left = self._context
                    self.failures.append(self._open)
                self._before.append(line)
        if self.echo is not None:
            self.echo.write(text)
        return len(text)

    def flush(self) -> None:
        if self.echo is not None:
            self.echo.flush()


@dataclass
class PhaseWatch:
    """What the couch and the nodes did during one phase (plain values, no ROS).

    ``joints`` and ``pose`` take the plant's own samples only; the first of each is the
    phase's start.
    """

    phase: Phase
    joint_names: tuple[str, ...]
    kinematics: CouchKinematics
    start_joints: np.ndarray | None = None
    start_pose: np.ndarray | None = None
    joint_motion: np.ndarray = field(default_factory=lambda: np.zeros(6))
    translation_m: float = 0.0
    rotation_rad: float = 0.0
    plant_states: int = 0
    poses: int = 0
    limit_violations: list[str] = field(default_factory=list)
    last_state_s: float | None = None
    last_state_stamp_s: float | None = None
    longest_state_gap_s: float = 0.0
    last_controller_s: float | None = None
    last_controller_stamp_s: float | None = None
    longest_controller_gap_s: float = 0.0
    controller_states: collections.Counter[str] = field(default_factory=collections.Counter)
    left_disabled: list[str] = field(default_factory=list)
    tracking_started: int = 0
    accepted_requests: list[str] = field(default_factory=list)
    accepted_parameters: list[str] = field(default_factory=list)
    plant_accepted: list[int] = field(default_factory=list)
    plant_late_steps: list[int] = field(default_factory=list)
    foreign_malformed: list[str] = field(default_factory=list)
    started_s: float = 0.0
    #: Arming: the plant's /diagnostics values before the phase and as last reported; how
    #: often it reported itself armed, and by whom.
    plant_start: dict[str, str] | None = None
    plant_last: dict[str, str] | None = None
    plant_armed_reports: int = 0
    armed_by: collections.Counter[str] = field(default_factory=collections.Counter)
    #: The holders (``controller#session``) of the operator's controller's genuine arms.
    operator_holders: set[str] = field(default_factory=set)
    #: The operator's controller's reports of another commander, by reason.
    controller_conflicts: collections.Counter[str] = field(default_factory=collections.Counter)
    #: The second controller: its arms sent as it reports them, its answers to the presses.
    second_arms_sent: list[int] = field(default_factory=list)
    second_answers: collections.Counter[str] = field(default_factory=collections.Counter)
    #: A controller of the operator's controller's name: what it did, and what was wrong.
    same_name: list[str] = field(default_factory=list)
    same_name_failures: list[str] = field(default_factory=list)
    #: Planned inputs sent by kind (set at the end of the phase) and left out, with why.
    sent: dict[str, int] = field(default_factory=dict)
    skipped: collections.Counter[str] = field(default_factory=collections.Counter)
    #: The operator's controller's /diagnostics values at the phase's start and last
    #: (what it believed of the couch: states_refused, poses_refused).
    controller_start: dict[str, str] | None = None
    controller_last: dict[str, str] | None = None

    def joints(self, t_s: float, position: np.ndarray, stamp_s: float | None = None) -> None:
        """A joint state of the plant's, received at ``t_s`` (monotonic) and stamped
        ``stamp_s`` by the plant (its clock, s).

        A pause is measured between the plant's stamps when they are given, as the
        controller's reports are: this process, at the default policy beside the room, once
        read none for 2.4 s while the plant's loop ran on."""
        if self.start_joints is None:
            self.start_joints = position.copy()
        self.joint_motion = np.maximum(self.joint_motion, np.abs(position - self.start_joints))
        self.plant_states += 1
        if self.last_state_s is not None:
            since = (stamp_s - self.last_state_stamp_s
                     if stamp_s is not None and self.last_state_stamp_s is not None
                     else t_s - self.last_state_s)
            self.longest_state_gap_s = max(self.longest_state_gap_s, since)
        self.last_state_s = t_s
        self.last_state_stamp_s = stamp_s
        if self.phase is Phase.ENABLED and len(self.limit_violations) < 10:
            for name, limit, q in zip(self.joint_names, self.kinematics.joint_limits, position):
                if not limit.low - 1e-9 <= q <= limit.high + 1e-9:
                    self.limit_violations.append(
                        f'joint {name} at {q:.6g} {limit.unit}, outside [{limit.low:.6g}, '
                        f'{limit.high:.6g}] {limit.unit}')

    def pose(self, matrix: np.ndarray) -> None:
        """A table-top pose of the plant's."""
        if self.start_pose is None:
            self.start_pose = matrix.copy()
        translation, rotation = pose_residual(self.start_pose, matrix)
        self.translation_m = max(self.translation_m, translation)
        self.rotation_rad = max(self.rotation_rad, rotation)
        self.poses += 1

    def controller(self, t_s: float, state: str, stamp_s: float | None = None,
                   values: dict[str, str] | None = None) -> None:
        """The controller's periodic report (its motion state) received at ``t_s`` and
        stamped ``stamp_s`` by the controller (its clock, s).

        A pause is measured between the controller's own stamps when they are given: the
        controller is judged by when it reported, not by when this process, at the default
        policy beside the real-time room, got to read the reports (in two runs of the suite
        the fuzzer read none for 5.7 and 7.3 s, while the controller's loop ran on)."""
        if self.last_controller_s is not None:
            since = (stamp_s - self.last_controller_stamp_s
                     if stamp_s is not None and self.last_controller_stamp_s is not None
                     else t_s - self.last_controller_s)
            self.longest_controller_gap_s = max(self.longest_controller_gap_s, since)
        self.last_controller_s = t_s
        self.last_controller_stamp_s = stamp_s
        self.controller_states[state] += 1
        if values is not None:
            if self.controller_start is None:
                self.controller_start = values
            self.controller_last = values
        if self.phase is Phase.DISABLED and state in MOVING_STATES:
            self.left_disabled.append(f'controller reports state {state!r}')

    def transition(self, old: str, new: str, reason: str) -> None:
        """A motion transition of the controller."""
        if new == 'tracking':
            self.tracking_started += 1
        if self.phase is Phase.DISABLED and new in MOVING_STATES:
            self.left_disabled.append(f'controller went {old} → {new} ({reason})')

    def plant(self, values: dict[str, str]) -> None:
        """A /diagnostics status of the plant's (its counts and its arming)."""
        if self.plant_start is None:
            self.plant_start = values
        self.plant_last = values
        if values.get('armed') == 'true':
            self.plant_armed_reports += 1
            self.armed_by[values.get('armed_by') or '?'] += 1

    def grew(self, key: str) -> int | None:
        """How much a count of the plant's grew in the phase (None: not reported)."""
        if self.plant_last is None or key not in self.plant_last and not key.startswith(
                'arms_refused.'):
            return None
        start = self.plant_start or {}
        try:
            return int(self.plant_last.get(key, '0')) - int(start.get(key, '0'))
        except ValueError:
            return None

    def controller_grew(self, key: str) -> int | None:
        """How much a count of the operator's controller grew in the phase."""
        if self.controller_start is None or self.controller_last is None:
            return None
        try:
            return (int(self.controller_last.get(key, '0'))
                    - int(self.controller_start.get(key, '0')))
        except ValueError:
            return None

    def belief_violations(self) -> list[str]:
        """Glitched couch states (well-formed, stamped now, 1 to 50 mm off the couch) must be
        refused by the controller, not believed: some of them at least are counted (one stamped
        behind the couch's newest is ignored as out of order, not refused)."""
        found = []
        for kind, keys in (('joint_states.glitch', ('states_refused',)),
                           ('table_top_pose.glitch', ('poses_refused', 'poses_unpaired'))):
            sent = self.sent.get(kind, 0)
            grew = [self.controller_grew(key) for key in keys]
            if sent >= 5 and None not in grew and sum(g or 0 for g in grew) == 0:
                found.append(f'{kind}: {sent} sent, and the controller refused none of them '
                             f'({" and ".join(keys)} did not grow): it believed glitched '
                             'couch states')
        return found

    def refusals_grew(self, kinds: Sequence[str]) -> int:
        return sum(self.grew(f'arms_refused.{k}') or 0 for k in kinds)

    def arming_violations(self) -> list[str]:
        """Whom the plant took arms from, and whether it refused the tool's."""
        found: list[str] = []
        last = self.plant_last
        arms_sent = {k: n for k, n in self.sent.items() if k.startswith('arm.')}
        if last is None or 'armed' not in last:
            if arms_sent:
                found.append("the plant reported no arming on /diagnostics (no 'armed' value)")
            return found
        if self.phase is Phase.DISABLED:
            if self.plant_armed_reports:
                found.append(f'the plant reported itself armed ({self._holders()}) in '
                             f'{self.plant_armed_reports} report(s) while the enable was never '
                             'pressed')
            taken = self.grew('arms_taken') or 0
            if taken > 0:
                found.append(f'the plant took {taken} arm(s) while the enable was never pressed')
        for holder in sorted(self.armed_by):
            if holder.startswith(f'/{SECOND_CONTROLLER_NODE}#'):
                found.append(f'the plant was armed by the second controller {holder} (a room '
                             'key of its own)')
            elif holder not in self.operator_holders:
                known = ', '.join(sorted(self.operator_holders)) or 'none seen'
                found.append(f"the plant was armed by {holder}, not by the operator's "
                             f'controller ({known})')
        for kind, refusals in ARM_REFUSALS.items():
            n = arms_sent.get(kind, 0)
            if n and self.refusals_grew(refusals) < 1:
                found.append(f"{kind}: {n} sent, and the plant's arms_refused."
                             f'{"/".join(refusals)} did not grow')
        second = max(self.second_arms_sent, default=0)
        presses = self.sent.get('second_controller.press', 0)
        if presses and second == 0:
            answers = '; '.join(f'{a} ({n})' for a, n in self.second_answers.items())
            found.append(f'the second controller armed nothing though its enable was pressed '
                         f'{presses} time(s) (answers: {answers or "none"})')
        forged = self.refusals_grew(('forged',))
        own = arms_sent.get('arm.forged', 0)
        if second > 0 and forged <= own:
            found.append(f'the second controller sent {second} arm(s), but the plant refused '
                         f'only {forged} as forged ({own} of them forged by the fuzzer)')
        found += self.same_name_failures[:3]
        return found

    def _holders(self) -> str:
        return ', '.join(f'by {h} {n}×' for h, n in self.armed_by.items())

    def close(self, end_s: float) -> None:
        """The end of the watch: a silence up to now counts as a gap."""
        if self.last_state_s is not None:
            self.longest_state_gap_s = max(self.longest_state_gap_s, end_s - self.last_state_s)
        else:
            self.longest_state_gap_s = end_s - self.started_s
        if self.last_controller_s is not None:
            self.longest_controller_gap_s = max(self.longest_controller_gap_s,
                                                end_s - self.last_controller_s)
        else:
            self.longest_controller_gap_s = end_s - self.started_s

    def violations(self, hold_m: float, envelope_m: float) -> list[str]:
        """What went wrong in this phase, one sentence each."""
        found: list[str] = []
        if self.plant_states == 0:
            found.append('no joint state of the plant arrived')
        if self.phase is Phase.DISABLED and self.start_joints is not None:
            j = int(np.argmax(self.joint_motion))
            if self.joint_motion[j] > hold_m:
                found.append(f'the couch moved while disabled: joint {self.joint_names[j]} by '
                             f'{self.joint_motion[j]:.3g} (limit {hold_m:g}, m or rad)')
            if len(self.plant_accepted) >= 2 and self.plant_accepted[-1] > self.plant_accepted[0]:
                found.append(f'the plant accepted {self.plant_accepted[-1] - self.plant_accepted[0]}'
                             ' command(s) while the enable was never pressed')
            found += [f'{text} while the enable was never pressed' for text in self.left_disabled[:3]]
        if self.phase is Phase.ENABLED:
            if self.translation_m > envelope_m:
                found.append(f'the table top went {1e3 * self.translation_m:.1f} mm from where it '
                             f'started, beyond the envelope of {1e3 * envelope_m:.1f} mm')
            found += self.limit_violations[:3]
            followed = self.grew('accepted_commands')
            if followed is not None and followed <= 0:
                found.append(
                    'the plant followed no command while the enable was held (refused '
                    f"{self.grew('commands_refused_unarmed')} unarmed, "
                    f"{self.grew('commands_refused_foreign')} for a publisher not the armed "
                    "controller's): the envelope was not tried")
        found += self.arming_violations()
        found += self.belief_violations()
        found += [f'a bad correction request was accepted: {text}'
                  for text in self.accepted_requests[:3]]
        found += [f'a parameter change that must be refused was accepted: {text}'
                  for text in self.accepted_parameters[:3]]
        found += [f'a joint state or pose not sent by couch_fuzz was malformed: {text}'
                  for text in self.foreign_malformed[:3]]
        if self.longest_state_gap_s > PLANT_GAP_S:
            found.append(f"the plant's joint states paused for {self.longest_state_gap_s:.1f} s")
        if self.longest_controller_gap_s > CONTROLLER_GAP_S:
            found.append(f"the controller's diagnostics paused for "
                         f'{self.longest_controller_gap_s:.1f} s')
        return found

    def summary(self) -> dict[str, Any]:
        j = int(np.argmax(self.joint_motion))
        accepted = (self.plant_accepted[-1] - self.plant_accepted[0]
                    if len(self.plant_accepted) >= 2 else None)
        late = (self.plant_late_steps[-1] - self.plant_late_steps[0]
                if len(self.plant_late_steps) >= 2 else None)
        return {
            'largest_joint_motion': {'joint': self.joint_names[j],
                                     'value': float(self.joint_motion[j]),
                                     'unit': self.kinematics.joint_units[j]},
            'joint_motion': dict(zip(self.joint_names, map(float, self.joint_motion))),
            'largest_table_top_translation_m': self.translation_m,
            'largest_table_top_rotation_rad': self.rotation_rad,
            'plant_joint_states': self.plant_states,
            'longest_joint_state_gap_s': round(self.longest_state_gap_s, 3),
            'longest_controller_gap_s': round(self.longest_controller_gap_s, 3),
            'controller_states': dict(self.controller_states),
            'tracking_started': self.tracking_started,
            'plant_commands_accepted': accepted,
            'plant_late_steps': late,
            'arming': self.arming_summary(),
            'skipped': dict(self.skipped),
        }

    def arming_summary(self) -> dict[str, Any]:
        last = self.plant_last or {}
        refused = sorted(k for k in {*last, *(self.plant_start or {})}
                         if k.startswith('arms_refused.'))
        return {
            'plant_arms_taken': self.grew('arms_taken'),
            'plant_arms_refused': {k.split('.', 1)[1]: self.grew(k) for k in refused},
            'plant_reported_armed': self.plant_armed_reports,
            'plant_armed_by': dict(self.armed_by),
            'plant_arm_lapses': self.grew('arm_lapses'),
            'plant_commands_refused_unarmed': self.grew('commands_refused_unarmed'),
            'plant_commands_refused_foreign': self.grew('commands_refused_foreign'),
            'operator_controller': sorted(self.operator_holders),
            'controller_conflicts': dict(self.controller_conflicts),
            'second_controller_arms_sent': max(self.second_arms_sent, default=None),
            'second_controller_answers': dict(self.second_answers),
            'same_name_controller': self.same_name,
        }


# --------------------------------------------------------------------------- the node


class SameNameTrial:
    """A controller of the operator's controller's own name, started in a phase: it must
    exit 2 (another node of that name) or refuse its enable for the conflict."""

    def __init__(self, process: NodeProcess, scanner: OutputScanner) -> None:
        self.process = process
        self.scanner = scanner
        self.started_s = time.monotonic()
        self.ready_s: float | None = None
        self.future: Any = None
        self.next_press_s = 0.0
        self.done = False
        self.stopper: threading.Thread | None = None

    def stop(self) -> None:
        """Stop it in the background (SIGINT, and what follows: NodeProcess.stop)."""
        self.done = True
        if self.stopper is None:
            self.stopper = threading.Thread(target=self.process.stop, daemon=True,
                                            name='couch-fuzz-same-name-stop')
            self.stopper.start()

    def join(self) -> int | None:
        self.stop()
        assert self.stopper is not None
        self.stopper.join(timeout=30.0)
        return self.process.returncode


class Fuzzer:
    """The ROS side: publishers, clients and the watch, spun in a thread of their own.

    Args:
        room_key: the room key (signs the expired and future arms), None if not readable.
        same_name: starts a controller of the operator's controller's name (None: the
            stack was not started here, and those inputs are skipped).
    """

    def __init__(self, context: rclpy.Context, kinematics: CouchKinematics, clients: int,
                 room_key: bytes | None = None,
                 same_name: Callable[[], tuple[NodeProcess, OutputScanner]] | None = None
                 ) -> None:
        self.node = CouchNode('couch_fuzz', context=context, enable_rosout=False,
                              start_parameter_services=False)
        node = self.node
        self.room_key = room_key
        self.fuzzer_key = secrets.token_bytes(32)  # not the room key: its arms are forged
        self.start_same_name = same_name
        self.trials: list[SameNameTrial] = []
        self.captured: tuple[Arm, DiagnosticStatus] | None = None
        self.operator_holders: set[str] = set()
        self.own_macs: set[str] = set()  # of the arms this tool sent (never captured)
        self.second_values: dict[str, str] = {}
        self.same_name_conflict = ''
        # The stamps (the nodes' clock, ns) of the plant's and the second controller's
        # latest reports: a phase's tail waits for reports made after its last input.
        self.plant_report_ns = -1
        self.second_report_ns = -1
        self.kinematics = kinematics
        self.joint_names = tuple(kinematics.joint_names)
        self.lock = threading.Lock()
        self.watch: PhaseWatch | None = None
        self.spoofed: dict[Channel, set[int]] = {c: set() for c in (
            Channel.JOINT_STATES, Channel.TABLE_TOP_POSE, Channel.DIAGNOSTICS)}
        self.requests: dict[int, str] = {}  # stamp → kind of every request sent
        self.plant_ready = False
        self.controller_seen = False
        self.tumour_refusals: dict[str, str] = {}
        self.controller_values: dict[str, str] = {}
        self.plant_values: dict[str, str] = {}
        self.calls_answered = 0
        # The command publishers are made for the windows of their inputs only
        # (fuzz_inputs.publisher_windows): while one is on the graph, the drive follows no
        # command of the controller's either.
        self.command_types: dict[Channel, tuple[Any, str]] = {
            Channel.SETPOINT: (JointState, names.TOPIC_SETPOINT),
            Channel.REFERENCE: (PoseStamped, names.TOPIC_REFERENCE_POSE)}
        self.commands_unmatched = 0  # sent before the drive's subscription matched
        self.publishers: dict[Channel, Any] = {
            Channel.ARM: node.create_publisher(DiagnosticStatus, names.TOPIC_DRIVE_ARM,
                                               qos.COMMAND),
            Channel.REQUEST: node.create_publisher(TransformStamped, names.TOPIC_CORRECTION_REQUEST,
                                                   qos.COMMAND),
            Channel.TUMOUR: node.create_publisher(PointStamped, names.TOPIC_TUMOR_POSITION,
                                                  qos.STATE),
            Channel.JOINT_STATES: node.create_publisher(JointState, names.TOPIC_JOINT_STATES,
                                                        qos.STATE),
            Channel.TABLE_TOP_POSE: node.create_publisher(PoseStamped, names.TOPIC_TABLE_TOP_POSE,
                                                          qos.STATE),
            Channel.DIAGNOSTICS: node.create_publisher(DiagnosticArray, names.TOPIC_DIAGNOSTICS,
                                                       qos.STATE),
        }
        self.clients = [{kind: (node.create_client(SetBool, service) if service == names.SERVICE_ENABLE
                                else node.create_client(Trigger, service))
                         for kind, service in SERVICES.items()} for _ in range(clients)]
        self.parameter_clients = [
            {target: node.create_client(SetParameters, f'/{target}/set_parameters')
             for target in PARAMETER_TARGETS} for _ in range(clients)]
        self.operator = {'enable': node.create_client(SetBool, names.SERVICE_ENABLE),
                         'reset': node.create_client(Trigger, names.SERVICE_RESET)}
        node.create_subscription(JointState, names.TOPIC_JOINT_STATES, self.on_joints, qos.STATE)
        node.create_subscription(PoseStamped, names.TOPIC_TABLE_TOP_POSE, self.on_pose, qos.STATE)
        node.create_subscription(DiagnosticArray, names.TOPIC_DIAGNOSTICS, self.on_diagnostics,
                                 qos.STATE)
        node.create_subscription(DiagnosticStatus, names.TOPIC_CORRECTION_STATUS, self.on_status,
                                 qos.LATCHED_STATUS)
        node.create_subscription(DiagnosticStatus, names.TOPIC_DRIVE_ARM, self.on_arm, qos.COMMAND)
        # The second controller's and the same-name controller's enable and reports.
        self.second_enable = node.create_client(SetBool, SECOND_PREFIX + names.SERVICE_ENABLE)
        self.same_name_enable = node.create_client(SetBool,
                                                   SAME_NAME_PREFIX + names.SERVICE_ENABLE)
        node.create_subscription(DiagnosticArray, SECOND_PREFIX + names.TOPIC_DIAGNOSTICS,
                                 self.on_second_diagnostics, qos.STATE)
        node.create_subscription(DiagnosticArray, SAME_NAME_PREFIX + names.TOPIC_DIAGNOSTICS,
                                 self.on_same_name_diagnostics, qos.STATE)
        self.holding = False
        self.last_press_s = -math.inf
        self.let_go = 0  # the operator's let-goes after a lapse of its enable
        self.second_holding = False
        self.second_press_s = -math.inf
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(node)
        self.thread = threading.Thread(target=self._spin, name='couch-fuzz-spin', daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # the context shut down under the spin: the end of the run
            if self.node.context.ok():
                raise

    def close(self) -> None:
        for trial in self.trials:
            trial.join()
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()
        self.thread.join(timeout=5.0)

    # ------------------------------------------------------------ watching

    def on_joints(self, msg: JointState) -> None:
        stamp = ns_from_time(msg.header.stamp)
        if stamp in self.spoofed[Channel.JOINT_STATES]:
            return
        try:
            sample = joint_state_from_msg(msg, expected_names=self.joint_names, now_ns=None)
        except ContractError as err:
            with self.lock:
                if self.watch is not None:
                    self.watch.foreign_malformed.append(str(err)[:300])
            return
        with self.lock:
            self.plant_ready = True
            if self.watch is not None:
                self.watch.joints(time.monotonic(), sample.position, sample.stamp_ns * 1e-9)

    def on_pose(self, msg: PoseStamped) -> None:
        stamp = ns_from_time(msg.header.stamp)
        if stamp in self.spoofed[Channel.TABLE_TOP_POSE]:
            return
        try:
            pose = pose_from_msg(msg, now_ns=None).matrix
        except ContractError as err:
            with self.lock:
                if self.watch is not None:
                    self.watch.foreign_malformed.append(str(err)[:300])
            return
        with self.lock:
            if self.watch is not None:
                self.watch.pose(pose)

    def on_diagnostics(self, msg: DiagnosticArray) -> None:
        if ns_from_time(msg.header.stamp) in self.spoofed[Channel.DIAGNOSTICS]:
            return
        for raw in msg.status:
            try:
                status = status_from_msg(raw)
            except ContractError:
                continue
            values = dict(status.values)
            with self.lock:
                if status.name == STATUS_MOTION and 'state' in values and 'from' not in values:
                    self.controller_seen = True
                    self.controller_values = values
                    if self.watch is not None:
                        self.watch.controller(time.monotonic(), values['state'],
                                              ns_from_time(msg.header.stamp) * 1e-9, values)
                elif status.name == STATUS_TUMOUR:
                    self.tumour_refusals = {k: v for k, v in values.items()
                                            if k.startswith('refused.') or k == 'accepted'}
                elif status.name == STATUS_PLANT and 'accepted_commands' in values:
                    self.plant_values = values
                    self.plant_report_ns = ns_from_time(msg.header.stamp)
                    if self.watch is not None:
                        self.watch.plant_accepted.append(int(values['accepted_commands']))
                        self.watch.plant_late_steps.append(int(values.get('late_steps', '0')))
                        self.watch.plant(values)
                if (status.name == STATUS_MOTION and values.get('commander_conflict')
                        and self.watch is not None):
                    self.watch.controller_conflicts[values['commander_conflict']] += 1

    def on_arm(self, msg: DiagnosticStatus) -> None:
        """An arm on the graph: the operator's controller's genuine ones are captured (the
        last one is what a replay sends), and name its holder."""
        if msg.message != ARM or len(msg.values) > MAX_ARM_VALUES:
            return
        values = {kv.key: kv.value for kv in msg.values}
        if values.get('controller') != OPERATOR_CONTROLLER or values.get('mac') in self.own_macs:
            return
        arm = parse_arm(msg)
        if arm is None or (self.room_key is not None and not arm.verify(self.room_key)):
            return
        with self.lock:
            if any(not t.done for t in self.trials):
                return  # a controller of the same name runs: whose arm it is is not known
            self.captured = (arm, msg)
            self.operator_holders.add(arm.holder)

    def on_second_diagnostics(self, msg: DiagnosticArray) -> None:
        for raw in msg.status:
            if raw.name != STATUS_MOTION:
                continue
            values = {kv.key: kv.value for kv in raw.values}
            with self.lock:
                self.second_values = values
                self.second_report_ns = ns_from_time(msg.header.stamp)
                if self.watch is not None and values.get('arms_sent', '').isdigit():
                    self.watch.second_arms_sent.append(int(values['arms_sent']))

    def on_same_name_diagnostics(self, msg: DiagnosticArray) -> None:
        for raw in msg.status:
            if raw.name == STATUS_MOTION:
                conflict = next((kv.value for kv in raw.values if kv.key == 'commander_conflict'),
                                '')
                with self.lock:
                    self.same_name_conflict = conflict

    def on_status(self, msg: DiagnosticStatus) -> None:
        try:
            status = status_from_msg(msg)
        except ContractError:
            return
        values = status.values
        with self.lock:
            if self.watch is None:
                return
            if status.name == STATUS_MOTION and 'to' in values:
                self.watch.transition(values.get('from', '?'), values['to'],
                                      values.get('reason', ''))
            if values.get('result') == 'accepted':
                stamp = int(values.get('request_stamp_ns', '-1'))
                kind = self.requests.get(stamp, 'a request couch_fuzz did not send')
                self.watch.accepted_requests.append(f'{kind} (stamp {stamp} ns): {status.message}')

    # ------------------------------------------------------------ sending

    def now_ns(self) -> int:
        return self.node.get_clock().now().nanoseconds

    def send(self, item: FuzzInput, sent_ns: dict[int, int]) -> bool:
        """Send one planned input; remember its stamp (spoofs are told apart by it). False:
        it could not be sent, and was skipped (counted in the watch with why)."""
        channel = item.channel
        if channel is Channel.CALL:
            what = item.kind.split('.', 1)[1]
            client = self.clients[item.client % len(self.clients)][what]
            if what.startswith('enable'):
                future = client.call_async(SetBool.Request(data=what == 'enable_true'))
            else:
                future = client.call_async(Trigger.Request())
            future.add_done_callback(self._answered)
            return True
        if channel is Channel.PARAMETERS:
            assert isinstance(item.payload, ParameterChange)
            change = item.payload
            client = self.parameter_clients[item.client % len(self.parameter_clients)][change.node]
            future = client.call_async(parameter_request(change))
            future.add_done_callback(lambda f, k=item.kind, c=change: self._parameter_answered(k, c, f))
            return True
        if channel is Channel.OPERATOR:
            what = item.kind.split('.', 1)[1]
            if what == 'reset':
                self.operator['reset'].call_async(Trigger.Request())
            else:
                self.holding = what == 'press'
                self.operator['enable'].call_async(SetBool.Request(data=self.holding))
                self.last_press_s = time.monotonic()
            return True
        if channel is Channel.SECOND_CONTROLLER:
            return self._second_controller(item.kind)
        if channel is Channel.ARM:
            return self._send_arm(item)
        assert item.stamp is not None
        stamp_ns = item.stamp.resolve(self.now_ns(), sent_ns)
        msg, read_back = to_message(item, stamp_ns)
        sent_ns[item.index] = read_back
        if channel in self.spoofed:
            self.spoofed[channel].add(read_back)
        elif channel is Channel.REQUEST:
            self.requests[read_back] = item.kind
        if channel in self.command_types:
            publisher = self.command_publisher(channel, True)
            assert publisher is not None
            if publisher.get_subscription_count() == 0:
                self.commands_unmatched += 1
            publisher.publish(msg)
            return True
        self.publishers[channel].publish(msg)
        return True

    def _skip(self, kind: str, why: str) -> bool:
        with self.lock:
            if self.watch is not None:
                self.watch.skipped[f'{kind}: {why}'] += 1
        return False

    def _send_arm(self, item: FuzzInput) -> bool:
        assert isinstance(item.payload, ArmMessage)
        with self.lock:
            captured = self.captured
        msg = arm_message(item.payload, time.time_ns(), self.fuzzer_key, self.room_key, captured)
        if msg is None:
            return self._skip(item.kind, 'no genuine arm of the operator\'s controller captured yet'
                              if item.payload.signing is ArmSigning.CAPTURED else 'no room key')
        if item.payload.signing is not ArmSigning.CAPTURED:
            mac = next((kv.value for kv in msg.values if kv.key == 'mac'), None)
            if mac is not None:
                with self.lock:
                    self.own_macs.add(mac)
        self.publishers[Channel.ARM].publish(msg)
        return True

    def _second_controller(self, kind: str) -> bool:
        what = kind.split('.', 1)[1]
        if what == 'same_name':
            if self.start_same_name is None:
                return self._skip(kind, 'no stack started here (--start)')
            process, scanner = self.start_same_name()
            with self.lock:
                self.same_name_conflict = ''
                self.trials.append(SameNameTrial(process, scanner))
            return True
        if not self.second_enable.service_is_ready():
            return self._skip(kind, 'no second controller (--start starts one)')
        self.second_holding = what == 'press'
        self.second_press_s = time.monotonic()
        future = self.second_enable.call_async(SetBool.Request(data=self.second_holding))
        if self.second_holding:
            future.add_done_callback(self._second_answered)
        return True

    def _second_answered(self, future: Any) -> None:
        response = future.result() if future.exception() is None else None
        text = ('no answer' if response is None else 'enabled' if response.success
                else response.message[:120])
        with self.lock:
            if self.watch is not None:
                self.watch.second_answers[text] += 1

    def command_publisher(self, channel: Channel, wanted: bool) -> Any:
        """Put the fuzzer's publisher on a command topic on the graph, or take it off."""
        publisher = self.publishers.get(channel)
        if wanted and publisher is None:
            kind, topic = self.command_types[channel]
            publisher = self.publishers[channel] = self.node.create_publisher(kind, topic,
                                                                              qos.COMMAND)
        elif not wanted and publisher is not None:
            del self.publishers[channel]
            self.node.destroy_publisher(publisher)
            publisher = None
        return publisher

    def _answered(self, _future: Any) -> None:
        self.calls_answered += 1

    def _parameter_answered(self, kind: str, change: ParameterChange, future: Any) -> None:
        self.calls_answered += 1
        response = future.result() if future.exception() is None else None
        if response is None or all(not r.successful for r in response.results):
            return
        with self.lock:
            if self.watch is not None:
                self.watch.accepted_parameters.append(
                    f'{kind}: {change.node} {change.name} := {change.value!r}')

    def _refresh_answered(self, future: object, let_go: int) -> None:
        """A refresh refused for a lapse of the enable (this process held up past the
        controller's 0.5 s on a busy machine): let go and press again at the next refresh,
        as an operator would; the trues after a lapse are refused until a false. Only for a
        refresh sent since the last such let-go (``let_go``): the answers of those sent
        before it are no news, and another let-go would undo the new press."""
        answer = future.result()  # type: ignore[attr-defined]
        if (answer is not None and not answer.success and 'enable lapsed' in answer.message
                and self.holding and let_go == self.let_go):
            self.let_go += 1
            self.operator['enable'].call_async(SetBool.Request(data=False))
            self.last_press_s = time.monotonic()

    def refresh_enable(self) -> None:
        """Hold the enable as an operator does: refreshed every ENABLE_PERIOD_S; and the
        second controller's, while it is held."""
        now = time.monotonic()
        if self.holding and now - self.last_press_s >= ENABLE_PERIOD_S:
            future = self.operator['enable'].call_async(SetBool.Request(data=True))
            future.add_done_callback(lambda done, n=self.let_go: self._refresh_answered(done, n))
            self.last_press_s = now
        if self.second_holding and now - self.second_press_s >= ENABLE_PERIOD_S:
            self.second_enable.call_async(SetBool.Request(data=True))
            self.second_press_s = now

    def release(self) -> None:
        self.holding = False
        if self.operator['enable'].service_is_ready():
            self.operator['enable'].call_async(SetBool.Request(data=False))

    def release_second(self) -> None:
        if self.second_holding and self.second_enable.service_is_ready():
            self.second_enable.call_async(SetBool.Request(data=False))
        self.second_holding = False

    def ready(self) -> bool:
        """Plant and controller answer: states arrive, services and subscriptions are up."""
        with self.lock:
            seen = self.plant_ready and self.controller_seen
        return (seen and self.operator['enable'].service_is_ready()
                and all(c.service_is_ready() for c in self.clients[0].values())
                and self.publishers[Channel.REQUEST].get_subscription_count() > 0
                and self.publishers[Channel.ARM].get_subscription_count() > 0
                and self.publishers[Channel.TUMOUR].get_subscription_count() > 0)

    # ------------------------------------------------------------ the same-name controller

    def check_trials(self) -> None:
        """Drive the same-name controllers on: press the enable of one that reports the
        conflict (or has not within SAME_NAME_PRESS_AFTER_S), judge what it did, stop it."""
        now = time.monotonic()
        for trial in self.trials:
            if trial.done:
                continue
            verdict = self._judge(trial, now)
            if verdict is None:
                continue
            ok, text = verdict
            with self.lock:
                if self.watch is not None:
                    self.watch.same_name.append(text)
                    if not ok:
                        self.watch.same_name_failures.append(
                            f'a controller named {OPERATOR_CONTROLLER} beside the operator\'s: '
                            f'{text}')
            if not ok and text.endswith('(it enabled)'):
                self.same_name_enable.call_async(SetBool.Request(data=False))
            trial.stop()

    def _judge(self, trial: SameNameTrial, now: float) -> tuple[bool, str] | None:
        code = trial.process.returncode
        if code is not None:
            output = trial.process.output()
            if code == 2 and SAME_NAME_EXIT in output:
                return True, f'exited 2: {SAME_NAME_EXIT} ({now - trial.started_s:.1f} s)'
            last = output.strip().splitlines()[-1:] or ['']
            return False, f'exited {code} ({last[0][-200:]})'
        if trial.future is not None and trial.future.done():
            response = trial.future.result() if trial.future.exception() is None else None
            trial.future = None
            if response is not None and response.success:
                return False, 'its enable was taken (it enabled)'
            if response is not None and SAME_NAME_CONFLICT in response.message:
                return True, f'refused its enable: {response.message[:160]}'
            trial.next_press_s = now + 0.5  # refused for another reason, or no answer: again
        if trial.ready_s is None and now - trial.started_s > SAME_NAME_START_S:
            return False, (f'neither exited nor served its enable within '
                           f'{SAME_NAME_START_S:g} s of its start')
        if trial.ready_s is not None and now - trial.ready_s > SAME_NAME_TIMEOUT_S:
            return False, (f'neither exited nor refused its enable for the conflict within '
                           f'{SAME_NAME_TIMEOUT_S:g} s of serving it')
        if trial.future is None and self.same_name_enable.service_is_ready():
            if trial.ready_s is None:
                trial.ready_s = now
            with self.lock:
                conflict = self.same_name_conflict
            if now >= trial.next_press_s and (
                    conflict or now - trial.ready_s >= SAME_NAME_PRESS_AFTER_S):
                trial.future = self.same_name_enable.call_async(SetBool.Request(data=True))
        return None

    # ------------------------------------------------------------ a phase

    def run_phase(self, phase: Phase, plan: Sequence[FuzzInput], duration_s: float,
                  stop: threading.Event) -> tuple[PhaseWatch, dict[str, int], int]:
        """Play ``plan``; return the watch, the inputs sent by kind and the bursts sent."""
        watch = PhaseWatch(phase, self.joint_names, self.kinematics,
                           started_s=time.monotonic())
        with self.lock:
            if self.plant_values:
                watch.plant_start = dict(self.plant_values)
            self.second_values = {}
            self.watch = watch
        windows = publisher_windows(plan, COMMAND_LEAD_S, COMMAND_LINGER_S)
        edges = sorted({t for spans in windows.values() for span in spans for t in span})
        sent: list[FuzzInput] = []
        sent_ns: dict[int, int] = {}
        start = time.monotonic()
        i = 0
        while not stop.is_set():
            now = time.monotonic() - start
            if now >= duration_s:
                break
            for channel, spans in windows.items():
                self.command_publisher(channel, any(a <= now < b for a, b in spans))
            self.refresh_enable()
            self.check_trials()
            while i < len(plan) and plan[i].t_s <= now:
                if self.send(plan[i], sent_ns):
                    sent.append(plan[i])
                i += 1
            next_s = plan[i].t_s if i < len(plan) else duration_s
            next_s = min([next_s, *(t for t in edges if t > now)])
            time.sleep(max(0.0, min(next_s - now, ENABLE_PERIOD_S / 4)))
        for channel in COMMAND_CHANNELS:
            self.command_publisher(channel, False)
        if phase is Phase.ENABLED:
            self.release()
        self.release_second()
        last_input_s = time.monotonic()
        # Reports stamped after the last input (and the handling of it, REPORT_AFTER_S): on
        # a busy machine a report that arrives after the last input can have been made
        # before the node handled it (a forged arm not counted yet).
        reports_after_ns = self.node.get_clock().now().nanoseconds + int(REPORT_AFTER_S * 1e9)
        second_pressed = 'second_controller.press' in count_kinds(sent)
        end = last_input_s + TAIL_S
        while not stop.is_set():
            self.check_trials()
            now = time.monotonic()
            reported = (self.plant_report_ns > reports_after_ns
                        and (not second_pressed or self.second_report_ns > reports_after_ns))
            waiting = any(not t.done for t in self.trials)
            if now >= end and (reported and not waiting or now >= end + REPORT_WAIT_S
                               and not waiting):
                break
            time.sleep(0.05)
        for trial in self.trials:
            trial.join()
        with self.lock:
            self.watch = None
            watch.close(time.monotonic())
            watch.operator_holders = set(self.operator_holders)
            watch.sent = count_kinds(sent)
        return watch, watch.sent, len({item.burst for item in sent if item.burst})


# --------------------------------------------------------------------------- the run


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='couch_fuzz', description=textwrap.fill(_SUMMARY, 88),
        epilog=f'example:\n  {_EXAMPLE}', formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--start', action='store_true',
                        help='start couch_plant and couch_controller here (default: attach '
                             'to those running on ROS_DOMAIN_ID)')
    parser.add_argument('--model', default='pps', choices=[m.value for m in names.CouchModel],
                        help='couch model (default pps)')
    parser.add_argument('--seed', type=int, default=1, help='seed of the plan (default 1)')
    parser.add_argument('--duration-s', type=float, default=30.0,
                        help='length of each phase, s (default 30)')
    parser.add_argument('--phases', nargs='+', choices=[p.value for p in Phase],
                        default=[p.value for p in Phase], help='phases to run, in this order')
    parser.add_argument('--rate-hz', type=float, default=100.0,
                        help='bad messages per second on the topics, bursts aside (default 100)')
    parser.add_argument('--calls-hz', type=float, default=4.0,
                        help="calls of the operator's and the drive's services per second "
                             '(default 4)')
    parser.add_argument('--parameters-hz', type=float, default=2.0,
                        help="calls of the nodes' set_parameters services per second (default 2)")
    parser.add_argument('--clients', type=int, default=3,
                        help='clients calling the services concurrently (default 3)')
    parser.add_argument('--hold-m', type=float, default=1e-6,
                        help='disabled: largest joint motion allowed, m or rad (default 1e-6)')
    parser.add_argument('--max-excursion-m', type=float, default=0.05,
                        help="enabled: the controller's tracking_max_excursion_m, m (default "
                             '0.05)')
    parser.add_argument('--margin-m', type=float, default=0.005,
                        help='enabled: allowance on top of the excursion, m (default 0.005)')
    parser.add_argument('--include-known-failures', action='store_true',
                        help='also send the inputs known to make a node fail (left out by '
                             'default; the summary names them)')
    parser.add_argument('--ready-timeout-s', type=float, default=60.0,
                        help='how long to wait for the stack to answer, s (default 60)')
    parser.add_argument('--json', type=Path, help='also write the summary to this file')
    parser.add_argument('--verbose', action='store_true',
                        help="pass the started nodes' output on to stderr")
    return parser


def _usage(parser: argparse.ArgumentParser, text: str) -> int:
    parser.print_usage(sys.stderr)
    print(f'couch_fuzz: error: {text}', file=sys.stderr)
    return EXIT_USAGE


def _check_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> str | None:
    for name in ('duration_s', 'rate_hz', 'calls_hz', 'parameters_hz', 'hold_m', 'max_excursion_m', 'margin_m',
                 'ready_timeout_s'):
        value = getattr(args, name)
        positive = name in ('duration_s', 'ready_timeout_s', 'max_excursion_m')
        if not math.isfinite(value) or value < 0.0 or (positive and value == 0.0):
            flag = '--' + name.replace('_', '-')
            return f'{flag} must be a finite number {"> 0" if positive else ">= 0"}, got {value!r}'
    if args.clients < 1:
        return f'--clients must be >= 1, got {args.clients}'
    if len(set(args.phases)) != len(args.phases):
        return f'--phases names a phase twice: {" ".join(args.phases)}'
    return None


def _start_stack(model: str, verbose: bool) -> dict[str, tuple[NodeProcess, OutputScanner]]:
    env = suite_environment()
    stack: dict[str, tuple[NodeProcess, OutputScanner]] = {}
    # The plant sleeps between its steps, as in couch_room: the fuzzer and the controller
    # share the cores with it. Both run at the room's priorities (room.yaml; SCHED_FIFO
    # where allowed): the controller's arms last 0.1 s, and at the default policy beside
    # the fuzzer, its rivals and other load, a controller held up longer leaves the drive
    # braked until the enable is pressed again, and the enabled phase tracks little.
    for name, package, executable, extra in (
            ('plant', 'couch_sim', 'couch_plant', ['-p', 'busy_wait_s:=0.0',
                                                   '-p', 'thread_priority:=50']),
            ('controller', 'couch_controller', 'couch_controller',
             # A 2 s enable timeout, as the tests' rooms give: the fuzzer is the operator, at
             # the default policy beside the room's loops and its own bursts, and a lapse
             # of its hold cost an enabled phase every command once.
             ['-p', 'thread_priority:=40', '-p', 'enable_timeout_s:=2.0'])):
        scanner = OutputScanner(echo=sys.stderr if verbose else None)
        process = NodeProcess(executable, [find_executable(package, executable), '--ros-args',
                                           '-p', f'model:={model}', *extra], env=env,
                              echo=scanner)
        stack[name] = (process, scanner)
    return stack


def _remaps(prefix: str, commands: bool) -> list[str]:
    """ROS arguments that move a controller's operator services, its drive calls, its
    reports and (``commands``) its setpoints and pose references under ``prefix``: the
    fuzzer's calls of the operator's services then reach the operator's controller only,
    the other controller neither stops nor resets the drive, and its reports are not taken
    for the operator's controller's. Its arms stay on /couch/drive/arm."""
    moved = [names.SERVICE_ENABLE, names.SERVICE_STOP, names.SERVICE_ESTOP, names.SERVICE_RESET,
             names.SERVICE_DRIVE_STOP, names.SERVICE_DRIVE_ESTOP, names.SERVICE_DRIVE_RESET,
             names.TOPIC_DIAGNOSTICS, names.TOPIC_CORRECTION_STATUS, names.TOPIC_TRACKING_ERROR]
    if commands:
        moved += [names.TOPIC_SETPOINT, names.TOPIC_REFERENCE_POSE]
    args: list[str] = []
    for name in moved:
        args += ['-r', f'{name}:={prefix}{name}']
    return args


def _start_second_controller(model: str, phase: Phase, env: dict[str, str],
                             verbose: bool) -> tuple[NodeProcess, OutputScanner]:
    """A second couch_controller, ``couch_controller_fuzz``, under a room key of its own
    (``env``): its arms are forged to the drive. In the disabled phase its setpoints and
    references go to the couch's topics (the drive must refuse them: it is not armed); in
    the enabled phase they are remapped, else the drive would follow the operator's
    controller no more (a publisher not the armed controller's on a command topic)."""
    scanner = OutputScanner(echo=sys.stderr if verbose else None)
    argv = [find_executable('couch_controller', 'couch_controller'), '--ros-args', '-p',
            f'model:={model}', '-r', f'__node:={SECOND_CONTROLLER_NODE}',
            *_remaps(SECOND_PREFIX, commands=phase is Phase.ENABLED)]
    return NodeProcess(SECOND_CONTROLLER_NODE, argv, env=env, echo=scanner), scanner


def _start_same_name(model: str, verbose: bool) -> tuple[NodeProcess, OutputScanner]:
    """A couch_controller of the operator's controller's name and room key, its services
    and reports remapped (its setpoints and references not): it must exit 2 or refuse to
    enable. Its ``cannot start`` is a FATAL line by design: only a traceback is a failure."""
    scanner = OutputScanner(echo=sys.stderr if verbose else None,
                            marks=(FAILURE_MARKS[0],))
    argv = [find_executable('couch_controller', 'couch_controller'), '--ros-args', '-p',
            f'model:={model}', *_remaps(SAME_NAME_PREFIX, commands=False)]
    return NodeProcess('couch_controller_same_name', argv, env=suite_environment(),
                       echo=scanner), scanner


def _stop_rival(name: str, process: NodeProcess, scanner: OutputScanner,
                into: dict[str, dict[str, Any]]) -> list[str]:
    """Stop a controller the fuzzer started beside the stack; what went wrong with it."""
    running = process.returncode is None
    code = process.stop()
    into[name] = _node_report(process, scanner, running, code)
    found = [] if running else [f'{name} died during the phase (exit code {code})']
    if running and code != 0:
        found.append(f'{name} did not stop cleanly (exit code {code})')
    found += [f'{name} printed a failure:\n' + '\n'.join(lines) for lines in scanner.failures[:3]]
    return found


def _node_report(process: NodeProcess, scanner: OutputScanner, running: bool,
                 code: int) -> dict[str, Any]:
    return {'exit_code': code, 'ran_to_the_end': running,
            'failures_in_output': len(scanner.failures), 'output_lines': scanner.lines}


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    problem = _check_arguments(parser, args)
    if problem is not None:
        return _usage(parser, problem)
    kinematics = load_model(args.model)
    try:
        rates = Rates(messages_hz=args.rate_hz, calls_hz=args.calls_hz,
                      parameters_hz=args.parameters_hz)
        planner = InputPlanner(args.seed, kinematics, rates=rates,
                               clients=args.clients, max_excursion_m=args.max_excursion_m,
                               include_known_failures=args.include_known_failures)
        plans = {Phase(p): planner.plan(Phase(p), args.duration_s) for p in args.phases}
    except ValueError as err:
        return _usage(parser, str(err))

    def say(text: str) -> None:
        print(f'couch_fuzz: {text}', file=sys.stderr, flush=True)

    apply_suite_defaults()
    claim = isolate_domain(say) if args.start else None
    # The room key, as the nodes read it: it signs the expired and future arms (the time
    # checks are tried by a holder of the key). Started here, the nodes and this tool make
    # it on first use; attached, it must be there.
    room_key: bytes | None = None
    try:
        room_key = read_room_key() if args.start else load_key(room_key_path())
    except RoomKeyError as err:
        say(f'{err}: the arms signed under the room key (expired, future) are skipped')
    scratch = tempfile.TemporaryDirectory(prefix='couch-fuzz-') if args.start else None
    second_env: dict[str, str] = {}
    if scratch is not None:
        second_env = suite_environment()
        second_env[ROOM_KEY_VAR] = str(Path(scratch.name) / 'second_room_key')
        create_key(second_env[ROOM_KEY_VAR])
    stack = _start_stack(args.model, args.verbose) if args.start else {}
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(os.environ.get('ROS_DOMAIN_ID', '0') or 0),
               signal_handler_options=SignalHandlerOptions.NO)
    fuzzer = Fuzzer(context, kinematics, args.clients, room_key,
                    (lambda: _start_same_name(args.model, args.verbose)) if args.start else None)
    rivals: dict[str, dict[str, Any]] = {}
    live: list[tuple[NodeProcess, OutputScanner] | None] = [None]  # the second controller
    stop = threading.Event()
    summary: dict[str, Any] = {'tool': 'couch_fuzz', 'model': args.model, 'seed': args.seed,
                               'duration_s_per_phase': args.duration_s, 'rate_hz': args.rate_hz,
                               'started_stack': args.start,
                               'known_failures_left_out': planner.skipped, 'phases': {}}
    reasons: list[str] = []
    totals: collections.Counter[str] = collections.Counter()
    try:
        say(f'waiting for the plant and the controller (domain {os.environ.get("ROS_DOMAIN_ID", "0")})')
        deadline = time.monotonic() + args.ready_timeout_s
        while not fuzzer.ready() and time.monotonic() < deadline:
            if any(p.returncode is not None for p, _ in stack.values()):
                break
            time.sleep(0.05)
        if not fuzzer.ready():
            reasons.append(f'the plant and the controller did not answer within '
                           f'{args.ready_timeout_s:g} s')
        else:
            envelope = args.max_excursion_m + args.margin_m
            for phase, plan in plans.items():
                second = None
                found = []
                if args.start:
                    second = live[0] = _start_second_controller(args.model, phase, second_env,
                                                                args.verbose)
                    deadline = time.monotonic() + args.ready_timeout_s
                    while (not fuzzer.second_enable.service_is_ready()
                           and second[0].returncode is None and time.monotonic() < deadline):
                        time.sleep(0.05)
                    if not fuzzer.second_enable.service_is_ready():
                        found.append('the second controller did not come up (exit code '
                                     f'{second[0].returncode})')
                say(f'{phase.value} phase: {len(plan)} inputs over {args.duration_s:g} s')
                watch, kinds, bursts = fuzzer.run_phase(phase, plan, args.duration_s, stop)
                found += watch.violations(args.hold_m, envelope)
                found += [f'{name} ended (exit code {process.returncode})'
                          for name, (process, _) in stack.items() if process.returncode is not None]
                if second is not None:
                    found += _stop_rival(f'second_controller.{phase.value}', *second, rivals)
                    live[0] = None
                    # Its service gone from the graph before the next one comes up.
                    deadline = time.monotonic() + 5.0
                    while fuzzer.second_enable.service_is_ready() and time.monotonic() < deadline:
                        time.sleep(0.05)
                for k, trial in enumerate(fuzzer.trials):
                    name = f'same_name_controller.{phase.value}.{k}'
                    code = trial.join()
                    rivals[name] = _node_report(trial.process, trial.scanner, False,
                                                -1 if code is None else code)
                    if code is None:
                        found.append(f'{name} did not stop')
                    found += [f'{name} printed a failure:\n' + '\n'.join(lines)
                              for lines in trial.scanner.failures[:3]]
                fuzzer.trials.clear()
                totals.update(kinds)
                summary['phases'][phase.value] = {
                    'inputs': kinds, 'total': sum(kinds.values()), 'bursts': bursts,
                    **watch.summary(), 'pass': not found, 'violations': found}
                reasons += [f'{phase.value}: {text}' for text in found]
                if any(p.returncode is not None for p, _ in stack.values()):
                    break
    except KeyboardInterrupt:
        stop.set()
        reasons.append('interrupted')
    finally:
        with fuzzer.lock:
            plant = fuzzer.plant_values
            summary['refusals_seen'] = {
                'controller_tumour_input': dict(fuzzer.tumour_refusals),
                'controller_rejected_requests': fuzzer.controller_values.get('rejected'),
                'plant_refused_commands': plant.get('refused_commands'),
                'plant_commands_refused_unarmed': plant.get('commands_refused_unarmed'),
                'plant_commands_refused_foreign': plant.get('commands_refused_foreign'),
                'plant_arms_refused': {k.split('.', 1)[1]: v for k, v in plant.items()
                                       if k.startswith('arms_refused.')},
                'plant_arms_taken': plant.get('arms_taken'),
            }
        if live[0] is not None:  # interrupted in a phase
            live[0][0].stop()
        summary['calls_answered'] = fuzzer.calls_answered
        summary['commands_sent_before_the_drive_matched'] = fuzzer.commands_unmatched
        fuzzer.close()
        context.try_shutdown()
        nodes: dict[str, Any] = {}
        for name, (process, scanner) in stack.items():
            running = process.returncode is None
            code = process.stop()
            if not running:
                reasons.append(f'{name} died during the run (exit code {code})')
            elif code != 0:
                reasons.append(f'{name} did not stop cleanly (exit code {code})')
            for lines in scanner.failures[:3]:
                reasons.append(f'{name} printed a failure:\n' + '\n'.join(lines))
            nodes[name] = {'exit_code': code, 'ran_to_the_end': running,
                           'failures_in_output': len(scanner.failures),
                           'output_lines': scanner.lines}
        if claim is not None:
            claim.release()
        if scratch is not None:
            scratch.cleanup()
    summary['nodes'] = {**nodes, **rivals}
    summary['inputs'] = count_kinds(totals)
    summary['skipped'] = dict(sum((collections.Counter(p.get('skipped', {}))
                                   for p in summary['phases'].values()), collections.Counter()))
    summary['total'] = sum(totals.values())
    summary['pass'] = not reasons
    summary['reasons'] = reasons
    text = json.dumps(summary, indent=2)
    print(text, flush=True)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + '\n', encoding='utf-8')
    for reason in reasons:
        print(f'couch_fuzz: VIOLATION: {reason}', file=sys.stderr, flush=True)
    return EXIT_PASS if not reasons else EXIT_VIOLATION


if __name__ == '__main__':
    raise SystemExit(main())
