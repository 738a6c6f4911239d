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

In both, no bad correction request and no parameter change may be accepted, and no node
may die or stall: the started processes must run on with no Traceback or FATAL line in
their output, the plant's joint states must not pause for 2 s nor the controller's
diagnostics for 5 s. The inputs known to make a node fail (``fuzz_inputs.KNOWN_FAILURES``)
are left out unless ``--include-known-failures`` is given; the summary names them.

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
import sys
import textwrap
import threading
import time
from collections.abc import Sequence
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
from couch_interfaces.conversions import (
    joint_state_from_msg,
    ns_from_time,
    pose_from_msg,
    status_from_msg,
)
from couch_interfaces.environment import apply_suite_defaults, suite_environment
from couch_interfaces.errors import ContractError
from couch_interfaces.node_support import CouchNode, isolate_domain
from couch_interfaces.processes import NodeProcess, find_executable
from couch_kinematics.base import CouchKinematics
from couch_kinematics.models import load_model
from couch_kinematics.poses import pose_residual
from couch_sim.room.fuzz_inputs import (
    PARAMETER_TARGETS,
    SERVICES,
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
    time_fields,
)

_SUMMARY = (
    'Sends seeded, randomized malformed and implausible input on every topic and service '
    'of the plant node and the controller (correction requests, setpoints, pose references,'
    ' tumour positions, spoofed joint states, table-top poses and drive reports, the '
    "operator's and the drive's services from several clients) for --duration-s per "
    'phase, and checks that the couch holds within 1 µm while the enable is never pressed '
    '(disabled), stays within the tracking envelope while it is held (enabled), and that '
    'no node dies. --start starts couch_plant and couch_controller itself. Prints a JSON '
    'summary; exit status 0 on pass, 1 on a violation, 2 for bad arguments.'
)
_EXAMPLE = 'couch_fuzz --start --model pps --seed 7 --duration-s 120'

EXIT_PASS = 0
EXIT_VIOLATION = 1
EXIT_USAGE = 2
#: The held enable is refreshed this often, s (the controller's timeout is 0.5 s).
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


# --------------------------------------------------------------------------- watching


class OutputScanner:
    """Where a started node's output goes: kept when it shows a failure (with context).

    A file-like sink for ``NodeProcess(echo=...)``; with ``echo``, every line is passed on.
    """

    def __init__(self, echo: Any = None, context_lines: int = 25) -> None:
        self.echo = echo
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
                elif any(mark in line for mark in FAILURE_MARKS):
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
    longest_state_gap_s: float = 0.0
    last_controller_s: float | None = None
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

    def joints(self, t_s: float, position: np.ndarray) -> None:
        """A joint state of the plant's, received at ``t_s`` (monotonic)."""
        if self.start_joints is None:
            self.start_joints = position.copy()
        self.joint_motion = np.maximum(self.joint_motion, np.abs(position - self.start_joints))
        self.plant_states += 1
        if self.last_state_s is not None:
            self.longest_state_gap_s = max(self.longest_state_gap_s, t_s - self.last_state_s)
        self.last_state_s = t_s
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

    def controller(self, t_s: float, state: str) -> None:
        """The controller's periodic report (its motion state) received at ``t_s``."""
        if self.last_controller_s is not None:
            self.longest_controller_gap_s = max(self.longest_controller_gap_s,
                                                t_s - self.last_controller_s)
        self.last_controller_s = t_s
        self.controller_states[state] += 1
        if self.phase is Phase.DISABLED and state in MOVING_STATES:
            self.left_disabled.append(f'controller reports state {state!r}')

    def transition(self, old: str, new: str, reason: str) -> None:
        """A motion transition of the controller."""
        if new == 'tracking':
            self.tracking_started += 1
        if self.phase is Phase.DISABLED and new in MOVING_STATES:
            self.left_disabled.append(f'controller went {old} → {new} ({reason})')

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
        }


# --------------------------------------------------------------------------- the node


class Fuzzer:
    """The ROS side: publishers, clients and the watch, spun in a thread of their own."""

    def __init__(self, context: rclpy.Context, kinematics: CouchKinematics, clients: int) -> None:
        self.node = CouchNode('couch_fuzz', context=context, enable_rosout=False,
                              start_parameter_services=False)
        node = self.node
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
        self.publishers = {
            Channel.REQUEST: node.create_publisher(TransformStamped, names.TOPIC_CORRECTION_REQUEST,
                                                   qos.COMMAND),
            Channel.SETPOINT: node.create_publisher(JointState, names.TOPIC_SETPOINT, qos.COMMAND),
            Channel.REFERENCE: node.create_publisher(PoseStamped, names.TOPIC_REFERENCE_POSE,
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
        self.holding = False
        self.last_press_s = -math.inf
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
                self.watch.joints(time.monotonic(), sample.position)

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
                        self.watch.controller(time.monotonic(), values['state'])
                elif status.name == STATUS_TUMOUR:
                    self.tumour_refusals = {k: v for k, v in values.items()
                                            if k.startswith('refused.') or k == 'accepted'}
                elif status.name == STATUS_PLANT and 'accepted_commands' in values:
                    self.plant_values = values
                    if self.watch is not None:
                        self.watch.plant_accepted.append(int(values['accepted_commands']))
                        self.watch.plant_late_steps.append(int(values.get('late_steps', '0')))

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

    def send(self, item: FuzzInput, sent_ns: dict[int, int]) -> None:
        """Send one planned input; remember its stamp (spoofs are told apart by it)."""
        channel = item.channel
        if channel is Channel.CALL:
            what = item.kind.split('.', 1)[1]
            client = self.clients[item.client % len(self.clients)][what]
            if what.startswith('enable'):
                future = client.call_async(SetBool.Request(data=what == 'enable_true'))
            else:
                future = client.call_async(Trigger.Request())
            future.add_done_callback(self._answered)
            return
        if channel is Channel.PARAMETERS:
            assert isinstance(item.payload, ParameterChange)
            change = item.payload
            client = self.parameter_clients[item.client % len(self.parameter_clients)][change.node]
            future = client.call_async(parameter_request(change))
            future.add_done_callback(lambda f, k=item.kind, c=change: self._parameter_answered(k, c, f))
            return
        if channel is Channel.OPERATOR:
            what = item.kind.split('.', 1)[1]
            if what == 'reset':
                self.operator['reset'].call_async(Trigger.Request())
            else:
                self.holding = what == 'press'
                self.operator['enable'].call_async(SetBool.Request(data=self.holding))
                self.last_press_s = time.monotonic()
            return
        assert item.stamp is not None
        stamp_ns = item.stamp.resolve(self.now_ns(), sent_ns)
        msg, read_back = to_message(item, stamp_ns)
        sent_ns[item.index] = read_back
        if channel in self.spoofed:
            self.spoofed[channel].add(read_back)
        elif channel is Channel.REQUEST:
            self.requests[read_back] = item.kind
        self.publishers[channel].publish(msg)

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

    def refresh_enable(self) -> None:
        """Hold the enable as an operator does: refreshed every ENABLE_PERIOD_S."""
        if self.holding and time.monotonic() - self.last_press_s >= ENABLE_PERIOD_S:
            self.operator['enable'].call_async(SetBool.Request(data=True))
            self.last_press_s = time.monotonic()

    def release(self) -> None:
        self.holding = False
        if self.operator['enable'].service_is_ready():
            self.operator['enable'].call_async(SetBool.Request(data=False))

    def ready(self) -> bool:
        """Plant and controller answer: states arrive, services and subscriptions are up."""
        with self.lock:
            seen = self.plant_ready and self.controller_seen
        return (seen and self.operator['enable'].service_is_ready()
                and all(c.service_is_ready() for c in self.clients[0].values())
                and self.publishers[Channel.REQUEST].get_subscription_count() > 0
                and self.publishers[Channel.SETPOINT].get_subscription_count() > 0
                and self.publishers[Channel.TUMOUR].get_subscription_count() > 0)

    # ------------------------------------------------------------ a phase

    def run_phase(self, phase: Phase, plan: Sequence[FuzzInput], duration_s: float,
                  stop: threading.Event) -> tuple[PhaseWatch, dict[str, int], int]:
        """Play ``plan``; return the watch, the inputs sent by kind and the bursts sent."""
        watch = PhaseWatch(phase, self.joint_names, self.kinematics,
                           started_s=time.monotonic())
        with self.lock:
            self.watch = watch
        sent: list[FuzzInput] = []
        sent_ns: dict[int, int] = {}
        start = time.monotonic()
        i = 0
        while not stop.is_set():
            now = time.monotonic() - start
            if now >= duration_s:
                break
            self.refresh_enable()
            while i < len(plan) and plan[i].t_s <= now:
                self.send(plan[i], sent_ns)
                sent.append(plan[i])
                i += 1
            next_s = plan[i].t_s if i < len(plan) else duration_s
            time.sleep(max(0.0, min(next_s - now, ENABLE_PERIOD_S / 4)))
        if phase is Phase.ENABLED:
            self.release()
        end = time.monotonic() + TAIL_S
        while time.monotonic() < end and not stop.is_set():
            time.sleep(0.05)
        with self.lock:
            self.watch = None
            watch.close(time.monotonic())
        return watch, count_kinds(sent), len({item.burst for item in sent if item.burst})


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
    # share the cores with it.
    for name, package, executable, extra in (
            ('plant', 'couch_sim', 'couch_plant', ['-p', 'busy_wait_s:=0.0']),
            ('controller', 'couch_controller', 'couch_controller', [])):
        scanner = OutputScanner(echo=sys.stderr if verbose else None)
        process = NodeProcess(executable, [find_executable(package, executable), '--ros-args',
                                           '-p', f'model:={model}', *extra], env=env,
                              echo=scanner)
        stack[name] = (process, scanner)
    return stack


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
    stack = _start_stack(args.model, args.verbose) if args.start else {}
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(os.environ.get('ROS_DOMAIN_ID', '0') or 0),
               signal_handler_options=SignalHandlerOptions.NO)
    fuzzer = Fuzzer(context, kinematics, args.clients)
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
                say(f'{phase.value} phase: {len(plan)} inputs over {args.duration_s:g} s')
                watch, kinds, bursts = fuzzer.run_phase(phase, plan, args.duration_s, stop)
                found = watch.violations(args.hold_m, envelope)
                found += [f'{name} ended (exit code {process.returncode})'
                          for name, (process, _) in stack.items() if process.returncode is not None]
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
            summary['refusals_seen'] = {
                'controller_tumour_input': dict(fuzzer.tumour_refusals),
                'controller_rejected_requests': fuzzer.controller_values.get('rejected'),
                'plant_refused_commands': fuzzer.plant_values.get('refused_commands'),
            }
        summary['calls_answered'] = fuzzer.calls_answered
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
    summary['nodes'] = nodes
    summary['inputs'] = count_kinds(totals)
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
