"""``couch_controller``: setup correction, tumour tracking and safe motion, in one node.

Correction and tracking share one motion state machine (``couch_controller.motion``), so
they live in one node: it serves the operator's ``/couch/enable`` (hold-to-run),
``/couch/stop``, ``/couch/estop`` and ``/couch/reset``, and passes stops on to the drive
(the plant node or the serial bridge) through ``/couch/drive/{stop,estop,reset}``.

Setup correction: a ``/couch/correction_request`` (TransformStamped, iec_fixed → table_top:
the motion to apply to the table top from where it is) is validated (frame, finiteness, unit
quaternion, stamp age, magnitude, the model's joint limits, keep-out zones), planned as a
time-optimal synchronized joint move, streamed on ``/couch/setpoint`` at the control rate,
and reported on ``/couch/correction_status``: ``accepted`` (setpoints, predicted move time)
or ``rejected`` (reason), then ``settled`` (residual, move time), ``not_settled`` or
``aborted``.

Tracking: ``/patient/tumor_position`` (PointStamped, displacement from the planned position,
stamped when true) drives ``/couch/reference_pose`` — the baseline pose (where the last
correction left the table top) minus the forecast displacement in the tracked directions —
and ``/couch/tracking_error`` (the tumour relative to the beam, from the measured pose).
Tracking starts when positions arrive while motion is enabled and idle, and holds (ends)
when they stop arriving for ``tracking_timeout_s``.

Every transition and rejection goes to ``/diagnostics`` and ``/couch/correction_status``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

import numpy as np
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped, PoseStamped, TransformStamped, Vector3Stamped
from rclpy.task import Future
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger

from couch_controller.correction import CorrectionPlan, CorrectionPlanner, CorrectionRejected
from couch_controller.drive_reports import HEAR_S, DriveReport, DriveReports
from couch_controller.motion import (
    KeepOutZone,
    MotionRefused,
    MotionState,
    Supervisor,
    SupervisorSettings,
    ZoneGuard,
)
from couch_controller.prediction import PREDICTOR_ALIASES, PREDICTORS, make_predictor, predictor_name
from couch_controller.repeats import RepeatedRejections
from couch_controller.tracking import AXES, LEAD_FRACTION, TrackingController
from couch_controller.tumour_input import Refusal, TumourGate, TumourLimits
from couch_interfaces import names, qos
from couch_interfaces.checks import MAX_FUTURE_S
from couch_interfaces.conversions import (
    JointSample,
    Level,
    StampedTransform,
    StampedVector,
    Status,
    joint_state_from_msg,
    joint_state_to_msg,
    point_from_msg,
    pose_from_msg,
    pose_to_msg,
    status_from_msg,
    status_to_msg,
    transform_from_msg,
    vector3_to_msg,
)
from couch_interfaces.drive_resets import ResetCount
from couch_interfaces.errors import ContractError
from couch_interfaces.node_support import CouchNode, declare_parameters, run_node
from couch_interfaces.params import NodeHelp, ParameterSpec
from couch_interfaces.realtime import (
    make_process_realtime,
    realtime_parameters,
    request_from_parameters,
)
from couch_kinematics.errors import KinematicsError
from couch_kinematics.models import load_model
from couch_kinematics.poses import pose_residual

STATUS_CORRECTION = names.STATUS_CORRECTION
STATUS_MOTION = names.STATUS_MOTION
STATUS_TUMOUR_INPUT = names.STATUS_TUMOUR_INPUT
#: How long a correction waits for the drive to answer a reset, s.
DRIVE_TIMEOUT_S = 2.0
#: How often the goal of a correction is published again, s.
GOAL_REPEAT_S = 0.25


PARAMETERS = (
    ParameterSpec('model', 'hexapod', 'couch model', choices=names.MODEL_NAMES),
    ParameterSpec('geometry_file', '', 'couch geometry YAML, with the joints\' position, speed '
                  'and acceleration limits (empty: the packaged one)'),
    ParameterSpec('control_rate_hz', 100.0, 'setpoint streaming and tracking rate', unit='Hz',
                  exclusive_minimum=0.0),
    ParameterSpec('enable_timeout_s', 0.5, 'hold-to-run: the enable must be refreshed this '
                  'often', unit='s', exclusive_minimum=0.0),
    ParameterSpec('state_timeout_s', 0.5, 'couch state older than this faults', unit='s',
                  exclusive_minimum=0.0),
    ParameterSpec('max_request_age_s', 0.5, 'oldest accepted correction request stamp',
                  unit='s', exclusive_minimum=0.0),
    ParameterSpec('tracking_timeout_s', 0.5, 'tumour positions older than this hold the couch',
                  unit='s', exclusive_minimum=0.0),
    ParameterSpec('following_error_m', 0.01, 'largest commanded − measured joint position',
                  unit='m', exclusive_minimum=0.0),
    ParameterSpec('following_error_rad', 0.05, 'same for revolute joints', unit='rad',
                  exclusive_minimum=0.0),
    ParameterSpec('following_lag_s', 0.5, 'the couch may follow the planned move this far '
                  'behind the plan (its goal reached it late) without a following error',
                  unit='s', minimum=0.0),
    ParameterSpec('tolerance_m', 1e-4, 'settled: table-top residual translation within',
                  unit='m', exclusive_minimum=0.0),
    ParameterSpec('tolerance_rad', math.radians(0.01), 'settled: residual rotation within',
                  unit='rad', exclusive_minimum=0.0),
    ParameterSpec('settle_hold_s', 0.1, 'settled: within tolerance for this long', unit='s',
                  exclusive_minimum=0.0),
    ParameterSpec('settle_timeout_s', 5.0, 'not settled this long after the predicted end: '
                  'reported', unit='s', exclusive_minimum=0.0),
    ParameterSpec('max_translation_m', 0.1, 'largest accepted correction translation',
                  unit='m', exclusive_minimum=0.0),
    ParameterSpec('max_rotation_deg', 10.0, 'largest accepted correction rotation', unit='deg',
                  exclusive_minimum=0.0, maximum=180.0),
    ParameterSpec('keep_out_zones', '[]', 'YAML list of {name, low_m: [x,y,z], high_m: '
                  '[x,y,z], buffer_m} boxes in iec_fixed'),
    ParameterSpec('keep_out_zones_file', '', 'YAML file with such a list (added to '
                  'keep_out_zones)'),
    ParameterSpec('buffer_speed_scale', 0.25, 'speed fraction for a move through a buffer '
                  'zone', exclusive_minimum=0.0, maximum=1.0),
    ParameterSpec('tracking_enabled', True, 'track when tumour positions arrive'),
    ParameterSpec('directions', ('longitudinal', 'vertical'), 'tracked directions',
                  choices=tuple(AXES), min_items=1, unique=True),
    ParameterSpec('predictor', 'pattern', 'forecast of the tumour position',
                  choices=(*PREDICTORS, *PREDICTOR_ALIASES)),
    # At most the lag estimator's largest lag (tracking.LagEstimator's max_lag_s).
    ParameterSpec('lag_s', 0.2, 'system latency the forecast covers (initial)', unit='s',
                  minimum=0.0, maximum=0.6),
    ParameterSpec('lead_fraction', LEAD_FRACTION, 'forecast this fraction of the lag ahead',
                  minimum=0.0, maximum=1.5),
    ParameterSpec('estimate_lag', True, 're-estimate the latency from the couch response'),
    ParameterSpec('estop_reset_hold_s', 1.0, 'a reset sooner than this after an e-stop is '
                  'refused (a released-button check)', unit='s', minimum=0.0),
    ParameterSpec('tumour_max_future_s', 0.05, 'tumour positions stamped further ahead of '
                  'this node\'s clock are refused (their age is bounded by '
                  'tracking_timeout_s)', unit='s', minimum=0.0),
    ParameterSpec('tumour_max_displacement_m', 0.04, 'tumour displacements farther from the '
                  'planned position are refused as implausible', unit='m',
                  exclusive_minimum=0.0),
    ParameterSpec('tumour_max_speed_m_s', 0.3, 'tumour positions implying a faster motion '
                  '(beyond tumour_noise_m) are refused as implausible', unit='m/s',
                  exclusive_minimum=0.0),
    ParameterSpec('tumour_noise_m', 0.002, 'imaging noise allowed on top of the speed bound',
                  unit='m', minimum=0.0),
    ParameterSpec('tracking_max_excursion_m', 0.05, 'tracking references farther from the '
                  'baseline are refused', unit='m', exclusive_minimum=0.0),
    ParameterSpec('tumour_max_refusals', 3, 'after this many refused tumour positions or '
                  'references in a row, tracking soft-stops', minimum=1),
    # The room's: 40, below the couch's own 1 kHz loops (50).
    *realtime_parameters('control loop (the executor and the middleware\'s threads)'),
)

HELP = NodeHelp(
    'couch_controller',
    'Setup correction, tumour tracking and safe motion in one node, with one motion state '
    'machine. A /couch/correction_request (TransformStamped, iec_fixed -> table_top) is '
    'validated (frame, stamp age, magnitude, joint limits, keep-out zones), planned as a '
    'synchronized joint move, streamed on /couch/setpoint and reported on '
    '/couch/correction_status; /patient/tumor_position drives /couch/reference_pose with a '
    'forecast of the tumour motion. Motion needs the hold-to-run /couch/enable; /couch/stop, '
    '/couch/estop and /couch/reset are passed on to the drive.',
    PARAMETERS,
    'couch_controller --ros-args -p model:=pps -p predictor:=ridge '
    '-p directions:="[lateral, longitudinal, vertical]"',
)


class ControllerNode(CouchNode):
    """See the module docstring."""

    def __init__(self) -> None:
        super().__init__('couch_controller')
        p = self._declare_parameters()
        try:
            self.kinematics = load_model(p['model'], p['geometry_file'] or None)
            zones = [KeepOutZone.from_dict(z) for z in (yaml.safe_load(p['keep_out_zones']) or [])]
            if p['keep_out_zones_file']:
                with open(p['keep_out_zones_file'], encoding='utf-8') as f:
                    zones += [KeepOutZone.from_dict(z) for z in (yaml.safe_load(f) or [])]
        except (KinematicsError, ValueError, OSError, yaml.YAMLError) as err:
            raise ContractError(f'couch_controller parameters: {err}') from err
        self.model = self.kinematics.model
        self.joint_names = names.joint_names(self.model)
        self.joint_units = self.kinematics.joint_units
        self.guard = ZoneGuard(zones, buffer_speed_scale=p['buffer_speed_scale'])
        self.planner = CorrectionPlanner(self.kinematics, self.kinematics.velocity_limits,
                                         self.kinematics.acceleration_limits,
                                         self.guard, p['max_translation_m'],
                                         math.radians(p['max_rotation_deg']))
        following = np.array([p['following_error_m'] if u == 'm' else p['following_error_rad']
                              for u in self.joint_units])
        self.following_limit = following
        try:
            self.supervisor = Supervisor(SupervisorSettings(
                p['enable_timeout_s'], p['state_timeout_s'], tuple(following),
                estop_reset_hold_s=p['estop_reset_hold_s']))
        except ContractError as err:
            raise ContractError(f'couch_controller parameters: {err}') from err
        self.p = p
        try:
            p['predictor'] = predictor_name(p['predictor'])
        except ValueError as err:
            raise ContractError(f'couch_controller parameters: {err}') from err
        self.tracking = TrackingController(make_predictor(p['predictor']), p['directions'],
                                           lag_s=p['lag_s'],
                                           estimate_lag=p['estimate_lag'] and p['predictor'] != 'none',
                                           stale_after_s=p['tracking_timeout_s'],
                                           lead_fraction=p['lead_fraction'])
        self.gate = TumourGate(self._tumour_limits(p))
        self.plan: CorrectionPlan | None = None
        self.goal_sent_s: float | None = None
        self.settled_since_s: float | None = None
        self.last_target: np.ndarray | None = None
        self.joints: JointSample | None = None
        self.joints_received_s: float | None = None
        self.last_tick_s: float | None = None
        # After a hold-up: until when the watchdogs still judge the world as at the last
        # punctual tick, and that tick's time.
        self.held_up_until_s = -math.inf
        self.punctual_tick_s = 0.0
        self.pose: np.ndarray | None = None
        self.pose_stamp_ns: int | None = None
        self.last_reference: np.ndarray | None = None
        self.reset_sent_s = -math.inf  # when the last reset went to the drive
        # Drive calls not answered yet (by call number: action, sent at) and waiting ones.
        self.drive_in_flight: dict[int, tuple[str, float]] = {}
        self.drive_queue: deque[str] = deque()
        self.drive_calls = 0
        # Which drive reports describe the drive after this node's resets.
        self.drive_reports = DriveReports()
        self.kept_reports: list[DriveReport] = []  # to follow once a reset is settled
        self.drive_state: str | None = None
        self.pending: tuple[StampedTransform, float] | None = None
        self.rejections = 0
        self.repeats = RepeatedRejections()  # which rejections are reported, see repeats.py
        self.accepted = 0
        # The stamp of the last request that began to execute: a request stamped at or
        # before it is a duplicate (repeated) or out of order, and is refused.
        self.executed_stamp_ns: int | None = None
        self.request_stamp_ns: int | None = None

        self.setpoint_pub = self.create_publisher(JointState, names.TOPIC_SETPOINT, qos.COMMAND)
        self.reference_pub = self.create_publisher(PoseStamped, names.TOPIC_REFERENCE_POSE,
                                                   qos.COMMAND)
        self.status_pub = self.create_publisher(DiagnosticStatus, names.TOPIC_CORRECTION_STATUS,
                                                qos.LATCHED_STATUS)
        self.error_pub = self.create_publisher(Vector3Stamped, names.TOPIC_TRACKING_ERROR,
                                               qos.STATE)
        self.diag_pub = self.create_publisher(DiagnosticArray, names.TOPIC_DIAGNOSTICS, qos.STATE)
        self.create_subscription(TransformStamped, names.TOPIC_CORRECTION_REQUEST,
                                 self.on_request, qos.COMMAND)
        self.create_subscription(JointState, names.TOPIC_JOINT_STATES, self.on_joints,
                                 qos.STATE_LATEST)
        self.create_subscription(PoseStamped, names.TOPIC_TABLE_TOP_POSE, self.on_pose,
                                 qos.STATE_LATEST)
        self.create_subscription(PointStamped, names.TOPIC_TUMOR_POSITION, self.on_tumour,
                                 qos.STATE)
        self.create_subscription(DiagnosticArray, names.TOPIC_DIAGNOSTICS, self.on_diagnostics,
                                 qos.STATE)
        # The e-stop first: rclpy's executor serves the services that are ready at once in
        # the order they were created.
        self.create_service(Trigger, names.SERVICE_ESTOP, self.on_estop)
        self.create_service(SetBool, names.SERVICE_ENABLE, self.on_enable)
        self.create_service(Trigger, names.SERVICE_STOP, self.on_stop)
        self.create_service(Trigger, names.SERVICE_RESET, self.on_reset)
        self.drive = {
            'stop': self.create_client(Trigger, names.SERVICE_DRIVE_STOP),
            'estop': self.create_client(Trigger, names.SERVICE_DRIVE_ESTOP),
            'reset': self.create_client(Trigger, names.SERVICE_DRIVE_RESET),
        }
        self.create_timer(1.0 / p['control_rate_hz'], self.on_tick)
        self.create_timer(1.0, self.publish_diagnostics)
        # The executor runs in this thread: the control loop, with the middleware's threads.
        self.realtime = make_process_realtime(request_from_parameters(p))
        for problem in self.realtime.problems:
            self.get_logger().warning(f'control loop: {problem}')
        self.get_logger().info(
            f'{self.model} controller: {len(zones)} keep-out zone(s), tracking '
            f'{"/".join(self.tracking.directions)} with {p["predictor"]} prediction, '
            f'control at {p["control_rate_hz"]:g} Hz')

    # ------------------------------------------------------------ parameters

    def _declare_parameters(self) -> dict:
        # Every value is checked against its spec (ranges, choices, finite floats).
        return declare_parameters(self, PARAMETERS)

    @staticmethod
    def _tumour_limits(p: dict) -> TumourLimits:
        try:
            return TumourLimits(
                max_age_s=float(p['tracking_timeout_s']),
                max_future_s=float(p['tumour_max_future_s']),
                max_displacement_m=float(p['tumour_max_displacement_m']),
                max_speed_m_s=float(p['tumour_max_speed_m_s']),
                noise_m=float(p['tumour_noise_m']),
                max_excursion_m=float(p['tracking_max_excursion_m']),
                max_consecutive_refusals=int(p['tumour_max_refusals']))
        except ValueError as err:
            raise ContractError(f'couch_controller parameters: {err}') from err

    # ------------------------------------------------------------ helpers

    def now_s(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def measured_at_s(self, now_s: float) -> float:
        """When the latest joint state was measured (its stamp), s.

        The stamp is the couch's own; it is kept within the last ``state_timeout_s`` before
        ``now_s``, so a wrong or hostile stamp can neither postpone nor advance the checks
        by more than the state timeout allows anyway.
        """
        assert self.joints is not None
        stamp_s = self.joints.stamp_ns * 1e-9
        return min(now_s, max(stamp_s, now_s - self.p['state_timeout_s']))

    def status(self, level: Level, message: str, values: dict | None = None,
               name: str = STATUS_CORRECTION) -> None:
        values = dict(values or {})
        values.setdefault('state', self.supervisor.state.value)
        msg = status_to_msg(Status(level, name, message, self.model, values))
        self.status_pub.publish(msg)
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [msg]
        self.diag_pub.publish(array)

    def reject(self, reason: str, stamp_ns: int | None = None, retry: bool = False) -> None:
        """Refuse a request. ``retry``: the request is sound, the couch could not take it
        now (motion not enabled, busy, one correction per press): send it again later."""
        self.rejections += 1
        held = self.repeats.report(stamp_ns, reason, self.now_s())
        if held is None:
            return  # the same request refused for the same reason within a second: counted
        more = f' ({held} more like it since the last report)' if held else ''
        self.get_logger().warning(f'correction rejected: {reason}; the couch holds{more}')
        values = {'result': 'rejected', 'reason': reason, 'retry': str(retry).lower(),
                  'repeats_held_back': str(held)}
        if stamp_ns is not None:
            values['request_stamp_ns'] = str(stamp_ns)
        self.status(Level.ERROR, f'rejected: {reason}{more}', values)

    def flush_transitions(self) -> None:
        while self.supervisor.transitions:
            t = self.supervisor.transitions.popleft()
            level = Level.ERROR if t.new in (MotionState.FAULT, MotionState.ESTOP) else Level.OK
            text = f'{t.old.value} → {t.new.value}: {t.reason}'
            self.get_logger().info(f'motion {text}')
            self.status(level, text, {'from': t.old.value, 'to': t.new.value,
                                      'reason': t.reason}, name=STATUS_MOTION)

    def run_drive_actions(self) -> None:
        """Pass the supervisor's drive actions on, in order, one at a time; an e-stop at once.

        The drive's stop, e-stop and reset are separate services, and calls to different
        services can overtake each other on the way. So a stop or reset waits until every
        earlier call is answered; an e-stop never waits, drops the stops and resets queued
        before it, and is sent again when a reset is answered while the e-stop is latched
        here (the drive may have taken that reset after the e-stop).
        """
        while self.supervisor.drive_actions:
            action = self.supervisor.drive_actions.popleft()
            if action == 'estop':
                for _ in range(self.drive_queue.count('reset')):  # the drive was never asked
                    self.kept_reports.extend(self.drive_reports.reset_dropped(self.now_s()))
                self.drive_queue.clear()
                self.call_drive('estop')
            else:
                if action == 'reset':
                    # Queued counts too: an enable pressed while this node's own stop is on
                    # its way queues a reset behind it, and the drive's report of that stop
                    # must not stop the couch again. Nor may a correction start before the
                    # drive has taken it (drive_ready).
                    self.drive_reports.reset_queued(self.now_s())
                self.drive_queue.append(action)
        self.send_queued_drive_action()

    def send_queued_drive_action(self) -> None:
        now_s = self.now_s()
        for key, (action, sent_s) in list(self.drive_in_flight.items()):
            if now_s - sent_s > DRIVE_TIMEOUT_S:
                self.get_logger().warning(f'drive {action} not answered within '
                                          f'{DRIVE_TIMEOUT_S:g} s')
                del self.drive_in_flight[key]
                if action == 'reset':
                    self.reset_settled(taken=False)
        while self.drive_queue and not self.drive_in_flight:
            if self.drive_queue[0] == 'reset' and not self.drive_reports.may_send_reset(now_s):
                return  # until the drive has reported once: see drive_reports
            self.call_drive(self.drive_queue.popleft())

    @property
    def drive_ready(self) -> bool:
        """No reset of this node's is queued or on its way: the drive runs as commanded."""
        return not self.drive_reports.resetting

    def call_drive(self, action: str) -> None:
        client = self.drive[action]
        if not client.service_is_ready():
            self.get_logger().warning(f'drive {action} service not available')
            if action == 'reset':
                self.reset_settled(taken=False)  # nothing to reset: the drive is not there yet
            return
        self.drive_calls += 1
        key = self.drive_calls
        self.drive_in_flight[key] = (action, self.now_s())
        if action == 'reset':
            self.reset_sent_s = self.now_s()
            reports = self.drive_reports
            reports.reset_dispatched()
            if not reports.heard:
                self.get_logger().warning(
                    f'no drive report within {HEAR_S:g} s: reset sent without the drive\'s '
                    'reset count (its reports around this reset are not ordered)')
            elif self.reset_sent_s - reports.queued_s > 0.05:
                self.get_logger().info(
                    f'reset sent after {self.reset_sent_s - reports.queued_s:.2f} s, when the '
                    'drive first reported')
        future = client.call_async(Trigger.Request())
        future.add_done_callback(lambda f, k=key, a=action: self._drive_answered(k, a, f))

    def _drive_answered(self, key: int, action: str, future: Future) -> None:
        awaited = self.drive_in_flight.pop(key, None) is not None  # not given up on
        result = future.result() if future.done() and future.exception() is None else None
        if result is not None and not result.success:
            self.get_logger().warning(f'drive {action} refused: {result.message}')
        if action == 'reset':
            if awaited:
                self.reset_settled(taken=result is not None and result.success)
        if action != 'estop' and self.supervisor.state is MotionState.ESTOP:
            self.call_drive('estop')  # the e-stop wins, whatever order the drive saw
        self.send_queued_drive_action()
        self.follow_kept_reports()
        if action == 'reset' and self.pending is not None and self.drive_ready \
                and self.state_ok() and self.now_s() >= self.held_up_until_s:
            # The request that waited for this reset starts now, not at the next tick (up
            # to a control period later). After a hold-up, or with the couch state looking
            # old, the next punctual tick decides, as in on_tick.
            self.serve_pending(self.now_s())
            self.flush_transitions()

    def on_diagnostics(self, msg: DiagnosticArray) -> None:
        """Follow the drive's own state (its ``drive_state`` on /diagnostics). A malformed
        status (a level that is none, a repeated key, a reset count that is not one) is
        not followed: logged, at most once a second."""
        for raw in msg.status:
            if not any(pair.key == names.DRIVE_STATE_KEY for pair in raw.values):
                continue
            try:
                status = status_from_msg(raw)
            except ContractError as err:
                self.get_logger().warning(f'drive report ignored: {err}',
                                          throttle_duration_sec=1.0)
                continue
            values = status.values
            resets = values.get(names.DRIVE_RESETS_KEY)
            report = DriveReport(status.name, values[names.DRIVE_STATE_KEY],
                                 None if resets is None else ResetCount.parse(resets))
            self.drive_state = report.state
            if self.drive_reports.admit(report, self.now_s()):
                self.follow_drive(report)
        if self.drive_queue and not self.drive_in_flight:
            self.send_queued_drive_action()  # a reset that waited to hear from the drive

    def reset_settled(self, taken: bool) -> None:
        """This node's reset was answered (``taken`` by the drive or not), given up on or
        dropped. The reports held back meanwhile are followed next, from a callback of its
        own (this may run deep inside the handling of a drive action)."""
        self.kept_reports.extend(self.drive_reports.reset_answered(taken, self.now_s()))

    def follow_kept_reports(self) -> None:
        """Follow the reports held back during a reset that was refused or not answered:
        they are the drive's present state."""
        while self.kept_reports:
            self.follow_drive(self.kept_reports.pop(0))

    def follow_drive(self, report: DriveReport) -> None:
        """The drive e-stopped, stopped or faulted on its own (a button on the couch, a
        direct call of its services): this node follows. A drive out of an e-stop that this
        node holds is e-stopped again. Which reports come here around this node's resets:
        :mod:`couch_controller.drive_reports`."""
        state, drive = report.state, report.drive
        sup, now_s = self.supervisor, self.now_s()
        if state == names.DriveState.ESTOP.value:
            if sup.state is not MotionState.ESTOP:
                sup.estop(now_s, f'the drive ({drive}) reports an e-stop')
                self.after_operator()
        elif sup.state is MotionState.ESTOP:
            if not self.drive_in_flight:
                self.get_logger().warning(f'the drive ({drive}) is {state} while the e-stop is '
                                          'latched: e-stopping it again')
                self.call_drive('estop')
        elif state == names.DriveState.FAULT.value and sup.may_move:
            sup.fault(now_s, f'the drive ({drive}) reports a fault')
            self.after_operator()
        elif state == names.DriveState.STOPPED.value and sup.may_move:
            sup.stop(now_s, f'the drive ({drive}) reports a stop')
            self.after_operator()

    # ------------------------------------------------------------ inputs

    # The couch's state must be its newest: a state stamped long before the newest one (a
    # bag played back with its own stamps beside the running couch) or ahead of this node's
    # clock would be taken for where the couch is now, and a tracking baseline or a
    # correction planned from it. The stamps are compared with each other, not with this
    # node's clock: a simulated couch stamps its own time, which falls behind the clock
    # when the machine is too busy to step it in real time.

    def old_state(self, stamp_ns: int, newest_ns: int | None) -> str | None:
        """Why a couch state stamped ``stamp_ns`` is not taken, or None."""
        ahead_s = (stamp_ns - self.now_ns()) * 1e-9
        if ahead_s > MAX_FUTURE_S:
            return (f'stamped {ahead_s:.3f} s ahead of this node\'s clock; at most '
                    f'{MAX_FUTURE_S:g} s is accepted')
        if newest_ns is not None:
            behind_s = (newest_ns - stamp_ns) * 1e-9
            if behind_s > self.p['state_timeout_s']:
                return (f'stamped {behind_s:.3f} s before the newest couch state; at most '
                        f'{self.p["state_timeout_s"]:g} s is accepted')
        return None

    def on_joints(self, msg: JointState) -> None:
        try:
            joints = joint_state_from_msg(msg, expected_names=self.joint_names, now_ns=None)
        except ContractError as err:
            self.get_logger().warning(f'joint state ignored: {err}', throttle_duration_sec=5.0)
            return
        newest = None if self.joints is None else self.joints.stamp_ns
        why = self.old_state(joints.stamp_ns, newest)
        if why is not None:
            self.get_logger().warning(f'joint state ignored: {why}', throttle_duration_sec=5.0)
            return
        if newest is None or joints.stamp_ns >= newest:
            self.joints = joints
        self.joints_received_s = self.now_s()

    def on_pose(self, msg: PoseStamped) -> None:
        try:
            pose = pose_from_msg(msg, now_ns=None)
        except ContractError as err:
            self.get_logger().warning(f'table-top pose ignored: {err}', throttle_duration_sec=5.0)
            return
        why = self.old_state(pose.stamp_ns, self.pose_stamp_ns)
        if why is not None:
            self.get_logger().warning(f'table-top pose ignored: {why}', throttle_duration_sec=5.0)
            return
        if self.pose_stamp_ns is None or pose.stamp_ns >= self.pose_stamp_ns:
            self.pose, self.pose_stamp_ns = pose.matrix, pose.stamp_ns

    def on_request(self, msg: TransformStamped) -> None:
        stamp_ns = None
        try:
            request = transform_from_msg(msg, now_ns=self.now_ns(),
                                         max_age_s=self.p['max_request_age_s'])
            stamp_ns = request.stamp_ns
        except ContractError as err:
            raw = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            self.reject(f'invalid request: {err}', raw)
            return
        executed = self.executed_stamp_ns
        if executed is not None and stamp_ns <= executed:
            self.reject('duplicate request: this stamp was executed already' if stamp_ns == executed
                        else 'request older than the last executed one', stamp_ns)
            return
        if self.pending is not None:
            self.reject('couch busy: another request waits for the drive', stamp_ns, retry=True)
            return
        if not self.drive_ready or not self.state_ok():
            # The drive is answering the reset that enabling sent: plan when it has. Or the
            # couch state looks old: on a busy machine this callback may run late, with the
            # fresh states still queued behind it; the next punctual tick decides.
            self.pending = (request, self.now_s())
            return
        self.start_correction(request)

    def start_correction(self, request: StampedTransform) -> None:
        now_s = self.now_s()
        stamp_ns = request.stamp_ns
        if not self.supervisor.may_move:
            self.reject(f'motion not allowed: couch {self.supervisor.state.value} '
                        f'({self.supervisor.reason})', stamp_ns, retry=True)
            return
        if self.supervisor.state is not MotionState.IDLE:
            self.reject(f'couch busy: {self.supervisor.state.value}', stamp_ns, retry=True)
            return
        if (self.joints is None or self.pose is None or self.joints_received_s is None
                or now_s - self.joints_received_s > self.p['state_timeout_s']):
            self.reject('no current couch state', stamp_ns, retry=True)
            return
        try:
            plan = self.planner.plan(request.matrix, self.pose, self.joints.position, now_s)
        except CorrectionRejected as err:
            self.reject(str(err), stamp_ns)
            return
        try:
            self.supervisor.begin(now_s, MotionState.MOVING)
        except MotionRefused as err:
            self.reject(str(err), stamp_ns, retry=True)
            return
        self.executed_stamp_ns = stamp_ns
        self.plan, self.settled_since_s = plan, None
        self.goal_sent_s = None
        self.request_stamp_ns = stamp_ns
        self.accepted += 1
        values = {'result': 'accepted', 'request_stamp_ns': str(stamp_ns)}
        values.update(plan.describe(self.joint_names, self.joint_units))
        self.get_logger().info(f'correction accepted: predicted move {plan.predicted_s:.2f} s')
        self.status(Level.OK, f'accepted: predicted move time {plan.predicted_s:.3f} s', values)
        self.flush_transitions()
        self.stream_correction(now_s)  # the first setpoint now, not at the next tick

    def serve_pending(self, now_s: float) -> None:
        if self.pending is None:
            return
        request, since_s = self.pending
        if self.drive_ready:
            self.pending = None
            self.start_correction(request)
        elif now_s - max(since_s, self.reset_sent_s) > DRIVE_TIMEOUT_S:
            self.pending = None
            self.reject(f'the drive did not answer its reset within {DRIVE_TIMEOUT_S:g} s',
                        request.stamp_ns, retry=True)

    def on_tumour(self, msg: PointStamped) -> None:
        """A tumour position: checked (stamp, plausibility) before it reaches the forecast.
        Refusals are counted and summarized on /diagnostics every second."""
        now_s = self.now_s()
        try:
            point = point_from_msg(msg, now_ns=None)
        except ContractError as err:
            self.refuse_tumour(now_s, self.gate.refuse(Refusal.MALFORMED, str(err)))
            return
        t_s = point.stamp_ns * 1e-9
        refusal = self.gate.check(t_s, point.vector_m, now_s)
        if refusal is None:
            try:
                self.tracking.measurement(t_s, point.vector_m)
            except ValueError as err:  # the predictor's own checks
                refusal = self.gate.refuse(Refusal.MALFORMED, str(err))
        if refusal is not None:
            self.refuse_tumour(now_s, refusal)
            return
        pose = self.pose
        if pose is not None:
            error = self.tracking.tracking_error_m(point.vector_m, pose)
            self.error_pub.publish(vector3_to_msg(StampedVector(error, point.stamp_ns)))

    def refuse_tumour(self, now_s: float, reason: str) -> None:
        """A refused tumour position or reference: the couch holds; after
        ``tumour_max_refusals`` in a row, tracking soft-stops."""
        if self.gate.too_many and self.supervisor.state is MotionState.TRACKING:
            self.supervisor.stop(now_s, f'tracking stopped: {self.gate.consecutive} tumour '
                                        f'positions or references refused in a row ({reason})')
            self.run_drive_actions()
            self.flush_transitions()

    # ------------------------------------------------------------ services

    def state_ok(self) -> bool:
        return (self.joints_received_s is not None
                and self.now_s() - self.joints_received_s <= self.p['state_timeout_s'])

    def on_enable(self, request: SetBool.Request, response: SetBool.Response) -> SetBool.Response:
        response.success, response.message = self.supervisor.enable(
            self.now_s(), request.data, self.state_ok())
        self.after_operator()
        return response

    def on_stop(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success, response.message = self.supervisor.stop(self.now_s())
        self.after_operator()
        return response

    def on_estop(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success, response.message = self.supervisor.estop(self.now_s())
        self.after_operator()
        return response

    def on_reset(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success, response.message = self.supervisor.reset(self.now_s(), self.state_ok())
        self.after_operator()
        return response

    def after_operator(self) -> None:
        self.abort_if_stopped()
        self.run_drive_actions()
        self.flush_transitions()

    # ------------------------------------------------------------ the loop

    def abort_if_stopped(self) -> None:
        state = self.supervisor.state
        if self.plan is not None and state is not MotionState.MOVING:
            reason = self.supervisor.reason
            self.status(Level.ERROR, f'aborted: {reason}',
                        {'result': 'aborted', 'reason': reason,
                         'request_stamp_ns': str(self.request_stamp_ns)})
            self.plan = None
            # The couch stopped somewhere between the start and the target: the last
            # settled target is no longer where it stands, and tracking must not drive it
            # there. The next tracking starts from where the couch is.
            self.last_target = None

    def on_tick(self) -> None:
        self.follow_kept_reports()
        now_s = self.now_s()
        previous_s, self.last_tick_s = self.last_tick_s, now_s
        judged_at_s = now_s
        if (previous_s is not None and now_s - previous_s > self.p['state_timeout_s'] / 2
                and now_s >= self.held_up_until_s):
            # This node was held up (a busy machine): the states and enables that arrived
            # meanwhile are still on their way in, behind this tick in the executor or
            # still in the middleware's own threads, which were held up too (one tick, as
            # this was first, was not enough on a loaded machine, nor was 0.2 s). For one
            # state timeout the watchdogs judge the world as it was at the last punctual
            # tick; then they judge the present. A couch that went silent, or an enable
            # that really stopped, is caught that much later, never missed (a hold-up within
            # that time does not extend it: a machine that holds this node up again and
            # again does not keep the watchdogs in the past).
            self.held_up_until_s = now_s + self.p['state_timeout_s']
            self.punctual_tick_s = previous_s
        if now_s < self.held_up_until_s:
            judged_at_s = self.punctual_tick_s
        age = None if self.joints_received_s is None else \
            max(0.0, judged_at_s - self.joints_received_s)
        following = None
        if self.plan is not None and self.joints is not None:
            # Compared at the time the couch measured its joints, not when they arrived: on a
            # busy machine the state can be a tick or more in flight, and the plan has moved
            # on meanwhile (a false following error of speed × delay).
            # The couch may also run up to following_lag_s behind the plan: the goal it
            # follows reached it that much later than the plan assumes.
            following = self.plan.move.following_error(
                self.measured_at_s(now_s), self.joints.position,
                lag_s=self.p['following_lag_s'], limit=self.following_limit)
        self.supervisor.tick(judged_at_s, age, following)
        self.abort_if_stopped()
        if judged_at_s == now_s:
            # Not on a tick after a hold-up: the couch state waiting behind it would look
            # old, and the request would be refused for it. The next tick serves it.
            self.serve_pending(now_s)
        if self.supervisor.state is MotionState.MOVING and self.plan is not None:
            self.stream_correction(now_s)
        self.track(now_s)
        self.run_drive_actions()
        self.flush_transitions()

    def stream_correction(self, now_s: float) -> None:
        """Command the correction; settled when the couch's own pose (forward kinematics of
        the measured joints) is within tolerance of the target for ``settle_hold_s``."""
        plan = self.plan
        assert plan is not None and self.joints is not None
        # Outside buffers the goal itself is the setpoint: the couch's own trajectory
        # generator moves time-optimally within the same limits (the plan is what the
        # following-error watchdog compares with). Through a buffer the controller streams
        # its slower profile, which the couch then follows exactly.
        # The goal is repeated every GOAL_REPEAT_S only (a lost message is made good, and a
        # serial line is not filled with copies); a streamed profile goes every tick.
        if plan.in_buffer or self.goal_sent_s is None or now_s - self.goal_sent_s >= GOAL_REPEAT_S:
            q = plan.move.position(now_s) if plan.in_buffer else plan.move.goal
            self.setpoint_pub.publish(joint_state_to_msg(JointSample(self.joint_names, q,
                                                                     stamp_ns=self.now_ns())))
            self.goal_sent_s = now_s
        if not plan.move.done(now_s):
            return
        try:
            pose = self.kinematics.forward(self.joints.position)
        except KinematicsError:
            return
        translation, rotation = pose_residual(plan.target_pose, pose)
        within = translation <= self.p['tolerance_m'] and rotation <= self.p['tolerance_rad']
        if within:
            # Settling is timed on the couch's measurements, so the reported move time is
            # the couch's, not this node's tick and the state's transport on top of it.
            measured_s = self.measured_at_s(now_s)
            if self.settled_since_s is None:
                self.settled_since_s = measured_s
            if measured_s - self.settled_since_s >= self.p['settle_hold_s']:
                self.finish(now_s, 'settled', Level.OK, translation, rotation)
            return
        self.settled_since_s = None
        if now_s > plan.move.t0_s + plan.predicted_s + self.p['settle_timeout_s']:
            self.finish(now_s, 'not_settled', Level.ERROR, translation, rotation)

    def finish(self, now_s: float, result: str, level: Level, translation_m: float,
               rotation_rad: float) -> None:
        plan = self.plan
        assert plan is not None
        end_s = now_s
        if result == 'settled':
            assert self.settled_since_s is not None  # finish('settled') comes after settling
            end_s = self.settled_since_s
        took = end_s - plan.move.t0_s
        values = {'result': result, 'request_stamp_ns': str(self.request_stamp_ns),
                  'residual_mm': f'{translation_m * 1e3:.4f}',
                  'residual_deg': f'{math.degrees(rotation_rad):.5f}',
                  'move_time_s': f'{took:.3f}', 'predicted_move_time_s': f'{plan.predicted_s:.3f}'}
        if self.pose is not None:  # the measured table top (for the hexapod: the extension)
            top_m, top_rad = pose_residual(plan.target_pose, self.pose)
            values['table_top_residual_mm'] = f'{top_m * 1e3:.4f}'
            values['table_top_residual_deg'] = f'{math.degrees(top_rad):.5f}'
        self.last_target = plan.target_pose
        self.tracking.set_baseline(plan.target_pose)
        self.plan = None
        self.supervisor.end(now_s, MotionState.MOVING, f'correction {result}')
        text = (f'{result}: residual {translation_m * 1e3:.3f} mm, '
                f'{math.degrees(rotation_rad):.4f}° after {took:.2f} s '
                f'(predicted {plan.predicted_s:.2f} s)')
        self.get_logger().info(f'correction {text}')
        self.status(level, text, values)

    def track(self, now_s: float) -> None:
        sup, trk = self.supervisor, self.tracking
        fresh = not trk.is_stale(now_s)
        if sup.state is MotionState.TRACKING and not fresh:
            age = (now_s - trk.last_measurement_s) if trk.last_measurement_s is not None else math.inf
            sup.end(now_s, MotionState.TRACKING,
                    f'tracking input stale ({age:.2f} s > {self.p["tracking_timeout_s"]:g} s): '
                    'holding')
            return
        if (sup.state is MotionState.IDLE and fresh and self.p['tracking_enabled']
                and self.drive_ready and self.pose is not None):
            baseline = self.tracking_baseline(self.pose)
            try:
                sup.begin(now_s, MotionState.TRACKING)
            except MotionRefused:
                return
            trk.set_baseline(baseline)
            # Tracking that stops and starts again (a release of the enable, a stop) goes on
            # about the same baseline: where the couch stands then is already shifted
            # against the tumour, and taken as the baseline it would be shifted once more.
            self.last_target = baseline
        if sup.state is not MotionState.TRACKING or self.pose is None:
            return
        reference = trk.reference(now_s)
        refusal = self.gate.check_offset(reference[:3, 3] - trk.baseline[:3, 3])
        if refusal is None:
            try:
                self.kinematics.inverse(reference)
            except KinematicsError as err:
                refusal = self.gate.refuse(Refusal.JOINT_LIMITS,
                                           f'tracking reference out of reach: {err}')
        if refusal is not None:
            self.refuse_tumour(now_s, refusal)  # the couch holds its last reference
            return
        zone, _ = self.guard.check_pose(reference)
        if zone is not None:
            sup.fault(now_s, f'tracking reference enters keep-out zone {zone!r}')
            return
        trk.observe(now_s, reference, self.pose)
        self.last_reference = reference
        self.reference_pub.publish(pose_to_msg(StampedTransform.from_matrix(
            reference, self.now_ns())))

    def tracking_baseline(self, pose: np.ndarray) -> np.ndarray:
        """What tracking moves about: the last settled correction's target, or the baseline
        of the last tracking, while the couch is still within the excursion limit of it,
        else where the couch is (it was moved since, or the last correction was aborted)."""
        target = self.last_target
        if target is not None:
            translation_m, _ = pose_residual(target, pose)
            if translation_m <= self.gate.limits.max_excursion_m:
                return target
        return pose

    def publish_tumour_summary(self) -> DiagnosticStatus:
        """The refusals of the last second, by kind, and in all: never silenced."""
        recent = self.gate.counts.take_recent()
        values = {'accepted': str(self.gate.accepted), 'refused': str(self.gate.counts.count),
                  **{f'refused.{k.value}': str(v) for k, v in self.gate.counts.total.items()},
                  **{f'refused_last_s.{k.value}': str(v) for k, v in recent.items()}}
        if recent:
            summary = ', '.join(f'{v} {k.value}' for k, v in recent.items())
            message = f'refused in the last second: {summary}; last: {self.gate.counts.last_reason}'
            self.get_logger().warning(f'tumour positions {message}')
        else:
            message = f'{self.gate.accepted} accepted, {self.gate.counts.count} refused in all'
        return status_to_msg(Status(Level.WARN if recent else Level.OK, STATUS_TUMOUR_INPUT,
                                    message, self.model, values))

    def publish_diagnostics(self) -> None:
        sup = self.supervisor
        values = {'state': sup.state.value, 'reason': sup.reason,
                  'accepted': str(self.accepted), 'rejected': str(self.rejections),
                  'tracking_lag_s': f'{self.tracking.lag_s:.3f}',
                  'drive_ready': str(self.drive_ready).lower(),
                  'drive_reports': str(self.drive_state),
                  'realtime': self.realtime.describe()}
        level = Level.ERROR if sup.state in (MotionState.FAULT, MotionState.ESTOP) else Level.OK
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status_to_msg(Status(level, STATUS_MOTION, sup.reason, self.model,
                                             values)), self.publish_tumour_summary()]
        self.diag_pub.publish(array)


def main(args: Sequence[str] | None = None) -> int:
    return run_node(ControllerNode, args, HELP)


if __name__ == '__main__':
    raise SystemExit(main())
