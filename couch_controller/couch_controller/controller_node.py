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

The node is thin: it declares the parameters, converts and validates the messages, and hands
them with the time to the pure :class:`~couch_controller.executor.CorrectionExecutor`, which
decides and returns the actions (setpoints, references, statuses, drive calls, log lines)
that the node then carries out, in order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped, PoseStamped, TransformStamped, Vector3Stamped
from rclpy.task import Future
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger

from couch_controller.correction import MOVE_RESPONSE_TIME_CONSTANT_S, CorrectionPlanner
from couch_controller.drive_reports import DriveReport
from couch_controller.errors import SettingsError
from couch_controller.executor import (
    Action,
    CallDrive,
    CorrectionExecutor,
    ExecutorSettings,
    Log,
    LogSeverity,
    PublishReference,
    PublishSetpoint,
    PublishStatus,
    PublishTrackingError,
    Reply,
)
from couch_controller.motion import (
    DriveAction,
    KeepOutZone,
    MotionState,
    Supervisor,
    SupervisorSettings,
    ZoneGuard,
)
from couch_controller.plausibility import PlausibilitySettings
from couch_controller.prediction import (
    PREDICTOR_ALIASES,
    PREDICTORS,
    AdaptivePredictor,
    predictor_name,
)
from couch_controller.tracking import (
    AXES,
    DEFAULT_PREDICTOR,
    GUARD_MEMORY_S,
    GUARD_WARMUP_S,
    LEAD_FRACTION,
    MAX_LAG_S,
    RESIDUAL_LAG_S,
    RESIDUAL_LEAD_FRACTION,
    RESPONSE_T1_S,
    RESPONSE_T2_S,
    UNCOMPENSATED_LAG_S,
    TrackingOptions,
    make_tracking,
)
from couch_controller.tumour_input import TumourGate, TumourLimits
from couch_interfaces import names, qos
from couch_interfaces.arming import ARM_LIFETIME_NS, Arm, ArmError, ended_text
from couch_interfaces.conversions import (
    JointSample,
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
from couch_interfaces.drive_arm import (
    MAX_ARM_VALUES,
    ROOM_KEY_PARAMETER,
    ArmStream,
    read_room_key,
)
from couch_interfaces.drive_arm import now_ns as arm_clock_ns
from couch_interfaces.drive_resets import ResetCount
from couch_interfaces.errors import ContractError
from couch_interfaces.node_support import CouchNode, declare_parameters, run_node
from couch_interfaces.params import NodeHelp, ParameterSpec
from couch_interfaces.realtime import (
    make_process_realtime,
    realtime_parameters,
    request_from_parameters,
)
from couch_interfaces.statuses import Level, StatusName
from couch_kinematics.errors import KinematicsError
from couch_kinematics.models import load_model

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
    ParameterSpec('move_response_time_constant_s', -1.0, 'the couch\'s lag behind a planned '
                  'move (first order), in the predicted move time; negative: the model\'s '
                  'figure (hexapod 0.27 s, others 0)', unit='s', minimum=-1.0, maximum=5.0),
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
    ParameterSpec('predictor', DEFAULT_PREDICTOR, 'forecast of the tumour position',
                  choices=(*PREDICTORS, *PREDICTOR_ALIASES)),
    ParameterSpec('compensate', True, 'invert the couch\'s identified response, so that the '
                  'forecast covers only the latency and the delay left'),
    ParameterSpec('response_t1_s', RESPONSE_T1_S, 'the couch response\'s lag time constant '
                  '(initial, until identified)', unit='s', minimum=0.0, maximum=1.0),
    ParameterSpec('response_t2_s', RESPONSE_T2_S, 'the couch response\'s zero time constant '
                  '(initial, until identified; at most response_t1_s)', unit='s',
                  minimum=0.0, maximum=1.0),
    ParameterSpec('identify_response', True, 'identify the couch response online'),
    # At most the lag estimator's largest lag (tracking.LagEstimator's max_lag_s).
    ParameterSpec('lag_s', UNCOMPENSATED_LAG_S, 'system latency the forecast covers without '
                  'the response inverse (initial)', unit='s', minimum=0.0, maximum=0.6),
    ParameterSpec('residual_lag_s', RESIDUAL_LAG_S, 'latency left after the response inverse '
                  '(initial)', unit='s', minimum=0.0, maximum=0.6),
    ParameterSpec('max_lag_s', MAX_LAG_S, 'largest latency estimate (at least lag_s, or '
                  'residual_lag_s with the response inverse)', unit='s',
                  exclusive_minimum=0.0, maximum=1.0),
    ParameterSpec('lead_fraction', LEAD_FRACTION, 'forecast this fraction of the lag ahead '
                  '(without the response inverse)', minimum=0.0, maximum=1.5),
    ParameterSpec('residual_lead_fraction', RESIDUAL_LEAD_FRACTION, 'forecast this fraction '
                  'of the lag left ahead (with the response inverse)', minimum=0.0, maximum=1.5),
    ParameterSpec('estimate_lag', True, 're-estimate the latency from the couch response'),
    ParameterSpec('guard_memory_s', GUARD_MEMORY_S, 'memory of the loop guard, which weighs '
                  'the prediction\'s correction to holding by the loops\' tracking errors '
                  '(0: no guard)', unit='s', minimum=0.0, maximum=3600.0),
    ParameterSpec('guard_warmup_s', GUARD_WARMUP_S, 'the loop guard acts only after this '
                  'much tracking', unit='s', minimum=0.0, maximum=3600.0),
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
    ParameterSpec('state_margin', 1.5, 'couch states are believed only if consistent with the '
                  'joints\' speed and acceleration limits times this since the last believed '
                  'one', minimum=1.0, maximum=10.0),
    ParameterSpec('state_noise_m', 2e-5, 'position allowance of a prismatic joint\'s measure',
                  unit='m', exclusive_minimum=0.0, maximum=0.01),
    ParameterSpec('state_noise_rad', 2e-5, 'position allowance of a revolute joint\'s '
                  'measure', unit='rad', exclusive_minimum=0.0, maximum=0.01),
    ParameterSpec('state_fault_after_s', 0.05, 'implausible couch states in a row over this '
                  'long (by their stamps) are an encoder fault', unit='s', exclusive_minimum=0.0,
                  maximum=1.0),
    ParameterSpec('state_confirm_s', 0.1, 'a correction is planned, and settled, only from '
                  'couch states consistent over this long', unit='s', exclusive_minimum=0.0,
                  maximum=2.0),
    ParameterSpec('pose_discrepancy_m', 1e-3, 'the table-top pose farther than this from the '
                  'forward kinematics of the joints is refused; a run of them faults', unit='m',
                  exclusive_minimum=0.0, maximum=0.05),
    ParameterSpec('pose_discrepancy_deg', 0.25, 'and rotated farther than this', unit='deg',
                  exclusive_minimum=0.0, maximum=10.0),
    ROOM_KEY_PARAMETER,
    ParameterSpec('drives', names.DRIVE_NODES, 'node names of the drives this controller arms '
                  'while the enable is held', min_items=1, max_items=8, unique=True),
    ParameterSpec('arm_rate_hz', 50.0, 'how often the drives are armed while the enable is '
                  'held (each arm lasts 0.1 s)', unit='Hz', minimum=20.0, maximum=1000.0),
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


#: Another controller's arm keeps this one from enabling for this long after it was seen, s.
OTHER_ARM_MEMORY_S = 0.5
#: A controller enables only once it has listened this long for another's arms, s (they come
#: at 20 Hz or more, once discovery has matched: 0.5 s announcements here).
LISTEN_BEFORE_ENABLE_S = 1.0


class ControllerNode(CouchNode):
    """See the module docstring. The decisions are the executor's
    (:class:`~couch_controller.executor.CorrectionExecutor`); this node converts and
    validates messages, hands them over with the time, and carries out the actions."""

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
        guard = ZoneGuard(zones, buffer_speed_scale=p['buffer_speed_scale'])
        planner = CorrectionPlanner(self.kinematics, self.kinematics.velocity_limits,
                                    self.kinematics.acceleration_limits,
                                    guard, p['max_translation_m'],
                                    math.radians(p['max_rotation_deg']),
                                    self._move_response_time_constant_s(p),
                                    p['tolerance_m'], p['tolerance_rad'])
        following = np.array([p['following_error_m'] if u == 'm' else p['following_error_rad']
                              for u in self.kinematics.joint_units])
        try:
            supervisor = Supervisor(SupervisorSettings(
                p['enable_timeout_s'], p['state_timeout_s'], tuple(following),
                estop_reset_hold_s=p['estop_reset_hold_s']))
        except ContractError as err:
            raise ContractError(f'couch_controller parameters: {err}') from err
        self.p = p
        try:
            p['predictor'] = predictor_name(p['predictor'])
        except ValueError as err:
            raise ContractError(f'couch_controller parameters: {err}') from err
        predict = p['predictor'] != 'none'
        compensating = predict and p['compensate']
        try:
            tracking = make_tracking(TrackingOptions(
                predict=predict, predictor=p['predictor'], directions=tuple(p['directions']),
                compensate=p['compensate'], response_t1_s=p['response_t1_s'],
                response_t2_s=p['response_t2_s'], identify_response=p['identify_response'],
                lag_s=p['residual_lag_s'] if compensating else p['lag_s'],
                max_lag_s=p['max_lag_s'],
                lead_fraction=(p['residual_lead_fraction'] if compensating
                               else p['lead_fraction']),
                estimate_lag=p['estimate_lag'], stale_after_s=p['tracking_timeout_s'],
                guard_memory_s=p['guard_memory_s'], guard_warmup_s=p['guard_warmup_s']))
        except SettingsError as err:
            raise ContractError(f'couch_controller parameters: {err}') from err
        try:
            settings = ExecutorSettings(
                tolerance_m=p['tolerance_m'], tolerance_rad=p['tolerance_rad'],
                settle_hold_s=p['settle_hold_s'], settle_timeout_s=p['settle_timeout_s'],
                following_lag_s=p['following_lag_s'], tracking_enabled=p['tracking_enabled'],
                plausibility=PlausibilitySettings(
                    margin=p['state_margin'], noise_m=p['state_noise_m'],
                    noise_rad=p['state_noise_rad'], fault_after_s=p['state_fault_after_s'],
                    confirm_s=p['state_confirm_s'], pose_bound_m=p['pose_discrepancy_m'],
                    pose_bound_rad=math.radians(p['pose_discrepancy_deg'])))
        except SettingsError as err:
            raise ContractError(f'couch_controller parameters: {err}') from err
        # The pure core that decides (``self.executor`` is rclpy's: what spins this node).
        self.core = CorrectionExecutor(planner, supervisor, tracking,
                                           TumourGate(self._tumour_limits(p)), settings,
                                           drive_available=self._drive_available)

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
            DriveAction.STOP: self.create_client(Trigger, names.SERVICE_DRIVE_STOP),
            DriveAction.ESTOP: self.create_client(Trigger, names.SERVICE_DRIVE_ESTOP),
            DriveAction.RESET: self.create_client(Trigger, names.SERVICE_DRIVE_RESET),
        }
        self.create_timer(1.0 / p['control_rate_hz'], self.on_tick)
        self.create_timer(1.0, self.publish_diagnostics)
        # Arming (couch_interfaces.arming): the drives follow this controller's setpoints and
        # references only while it arms them, which it does while the enable is held and
        # nothing stops motion. One commander: another controller of this name on the graph,
        # or one arming the drives, keeps this one from enabling.
        self.drives = tuple(p['drives'])
        self.arms = ArmStream(self, read_room_key(p['room_key_file']),
                              [self.setpoint_pub, self.reference_pub])
        self.arms.resolve()  # RoomKeyError (no start) if another node of this name publishes
        self.room_key = self.arms.signer.key
        self.arm_holder = self.arms.holder  # how the drives name this controller
        self.armed = False
        self.press = 0  # the enable's presses that armed the drives
        self.last_arm_ns = 0  # when the last arm (or disarm) was sent, on the arms' clock
        self.conflict = ''  # why another commander keeps this one from enabling ('' none)
        self.other_arm_s = -math.inf  # monotonic-ish ROS time of another commander's arm
        self.other_arm_by = ''
        self.same_name = 1  # nodes of this controller's name on the graph, itself included
        self.started_s = self.now_s()
        self.create_subscription(DiagnosticStatus, names.TOPIC_DRIVE_ARM, self.on_arm_seen,
                                 qos.COMMAND)
        self.create_timer(1.0 / p['arm_rate_hz'], self.on_arm_tick)
        self.create_timer(0.5, self.check_commanders)
        # The executor runs in this thread: the control loop, with the middleware's threads.
        self.realtime = make_process_realtime(request_from_parameters(p))
        for problem in self.realtime.problems:
            self.get_logger().warning(f'control loop: {problem}')
        self.get_logger().info(
            f'{self.model} controller: {len(zones)} keep-out zone(s), tracking '
            f'{"/".join(tracking.directions)} with {p["predictor"]} prediction, '
            f'control at {p["control_rate_hz"]:g} Hz')

    # ------------------------------------------------------------ parameters

    def _declare_parameters(self) -> dict:
        # Every value is checked against its spec (ranges, choices, finite floats).
        return declare_parameters(self, PARAMETERS)

    def _move_response_time_constant_s(self, p: dict) -> float:
        """The couch's lag for the predicted move time: the parameter, or the model's."""
        value = float(p['move_response_time_constant_s'])
        return value if value >= 0.0 else MOVE_RESPONSE_TIME_CONSTANT_S.get(self.model, 0.0)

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

    # ------------------------------------------------------------ the executor's actions

    def now_s(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def perform(self, actions: Sequence[Action]) -> None:
        """Carry out the executor's actions, in order."""
        for action in actions:
            if isinstance(action, CallDrive):
                self.call_drive(action)
            elif isinstance(action, PublishSetpoint):
                self.setpoint_pub.publish(joint_state_to_msg(JointSample(
                    self.joint_names, action.position, stamp_ns=self.now_ns())))
            elif isinstance(action, PublishReference):
                self.reference_pub.publish(pose_to_msg(StampedTransform.from_matrix(
                    action.table_top2room, self.now_ns())))
            elif isinstance(action, PublishTrackingError):
                self.error_pub.publish(vector3_to_msg(StampedVector(action.error_m,
                                                                    action.stamp_ns)))
            elif isinstance(action, PublishStatus):
                self.status(action)
            elif isinstance(action, Log):
                if action.severity is LogSeverity.INFO:
                    self.get_logger().info(action.text)
                else:
                    self.get_logger().warning(action.text)

    def status(self, action: PublishStatus) -> None:
        msg = status_to_msg(Status(action.level, action.name, action.message, self.model,
                                   action.values))
        self.status_pub.publish(msg)
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [msg]
        self.diag_pub.publish(array)

    def _drive_available(self, action: DriveAction) -> bool:
        return self.drive[action].service_is_ready()

    def call_drive(self, call: CallDrive) -> None:
        future = self.drive[call.action].call_async(Trigger.Request())
        future.add_done_callback(lambda f, c=call: self._drive_answered(c, f))

    def _drive_answered(self, call: CallDrive, future: Future) -> None:
        result = future.result() if future.done() and future.exception() is None else None
        if result is not None and not result.success:
            self.get_logger().warning(f'drive {call.action.value} refused: {result.message}')
        taken = result is not None and bool(result.success)
        self.perform(self.core.drive_answered(call, taken, self.now_s()))

    # ------------------------------------------------------------ services

    def _answer(self, reply: Reply, response: Trigger.Response | SetBool.Response) -> None:
        self.perform(reply.actions)
        # A press arms the drives now, a release or a stop disarms them now: not at the
        # next arm tick (up to 1/arm_rate_hz later).
        if self.core.supervisor.may_move != self.armed:
            self.on_arm_tick()
        response.success, response.message = reply.success, reply.message

    def on_enable(self, request: SetBool.Request, response: SetBool.Response) -> SetBool.Response:
        conflict = self.commander_conflict() if request.data else ''
        if conflict:
            response.success, response.message = False, f'cannot enable: {conflict}'
            self.get_logger().warning(response.message, throttle_duration_sec=1.0)
            return response
        self._answer(self.core.enable(bool(request.data), self.now_s()), response)
        return response

    # ------------------------------------------------------------ arming

    def on_arm_tick(self) -> None:
        """Arm the drives while motion may be commanded; disarm once when it may not.

        A controller that sent no arm for longer than an arm lives (it was held up: a stall,
        a SIGSTOP, a machine too busy) stops at once, before it arms again: its drives'
        arms have lapsed, or are about to, and a drive takes no arm of that press again. It
        does not wait for a drive to report the lapse, which took up to a second more (the
        report published while it was held up was not always delivered)."""
        now_ns = arm_clock_ns()
        gap_s = (now_ns - self.last_arm_ns) * 1e-9
        if self.armed and gap_s > ARM_LIFETIME_NS * 1e-9:
            reason = (f'held up {gap_s:.2f} s, this controller lost its arm of the drives (no '
                      f'arm of it reached them within {ARM_LIFETIME_NS * 1e-9:g} s); release '
                      'the enable and press it again')
            self.get_logger().error(reason)
            self.perform(self.core.arm_lost(reason, self.now_s()))
        active = self.core.supervisor.may_move and not self.conflict
        if active and not self.armed:
            self.press += 1  # a new press of the enable: a drive whose arm lapsed takes it
        if active or self.armed:
            self.arms.arm(self.drives, armed=active, press=self.press)
            self.last_arm_ns = now_ns
        self.armed = active

    def on_arm_seen(self, msg: DiagnosticStatus) -> None:
        """An arm on the graph: another controller's genuine, live arm is a conflict."""
        if len(msg.values) > MAX_ARM_VALUES:
            return
        try:
            arm = Arm.parse(msg.name, msg.message,
                            {kv.key: kv.value for kv in msg.values})
        except ArmError:
            return
        if arm.session == self.arms.signer.session or not arm.armed:
            return
        if arm.verify(self.room_key) and arm.expires_ns > arm_clock_ns():
            self.other_arm_s = self.now_s()
            self.other_arm_by = arm.holder

    def _check_arm_report(self, raw: DiagnosticStatus) -> None:
        """A drive that reports this controller's arm of the present press ended while the
        controller still arms it: the arms did not reach it in time (a stall, a lost link)
        and the drive braked. The controller stops too, with the reason: it must not carry
        on as if moving, and the drive takes no arm of this press again."""
        if not self.armed or raw.name.split(':')[0] not in self.drives:
            return
        ended = next((kv.value for kv in raw.values if kv.key == 'arm_ended'), None)
        if ended != ended_text(self.arm_holder, self.press):
            return
        reason = (f'{raw.name} lost its arm (no arm of this controller reached it within '
                  f'0.1 s); release the enable and press it again')
        self.get_logger().error(reason)
        self.perform(self.core.arm_lost(reason, self.now_s()))
        self.on_arm_tick()

    def commander_conflict(self) -> str:
        """Why another commander keeps this controller from enabling now ('' if none):
        another node of its name (always), or, unless this controller holds the drives
        already, another controller's genuine live arm, or a start too recent to have heard
        one."""
        if self.same_name > 1:
            return (f'{self.same_name} nodes named {self.get_fully_qualified_name()} on the '
                    'graph: one commander at a time (stop the other, or rename one)')
        if self.armed:
            return ''  # the holder: the drives refuse the other's arms
        if self.now_s() - self.other_arm_s < OTHER_ARM_MEMORY_S:
            return f'the drives are armed by another controller ({self.other_arm_by})'
        if self.now_s() - self.started_s < LISTEN_BEFORE_ENABLE_S:
            return ('starting: listening for another controller\'s arms for '
                    f'{LISTEN_BEFORE_ENABLE_S:g} s')
        return ''

    def check_commanders(self) -> None:
        """Another node of this name, or another controller arming the drives: this one
        then neither enables nor arms (and lets go if it was enabled)."""
        me = self.get_name(), self.get_namespace()
        self.same_name = sum(1 for n in self.get_node_names_and_namespaces() if n == me)
        conflict = self.commander_conflict()
        if conflict.startswith('starting'):
            conflict = ''
        if conflict and conflict != self.conflict:
            self.get_logger().error(f'{conflict}: not enabling')
            if self.core.supervisor.may_move:
                self.perform(self.core.enable(False, self.now_s()).actions)
        elif self.conflict and not conflict:
            self.get_logger().info('the other commander is gone: the enable may be pressed')
        self.conflict = conflict

    def on_stop(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self._answer(self.core.stop(self.now_s()), response)
        return response

    def on_estop(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self._answer(self.core.estop(self.now_s()), response)
        return response

    def on_reset(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self._answer(self.core.reset(self.now_s()), response)
        return response

    # ------------------------------------------------------------ inputs

    def on_tick(self) -> None:
        self.perform(self.core.tick(self.now_s()))

    def on_diagnostics(self, msg: DiagnosticArray) -> None:
        """Follow the drive's own state (its ``drive_state`` on /diagnostics). A malformed
        status (a level that is none, a repeated key, a reset count that is not one) is
        not followed: logged, at most once a second."""
        reports = []
        for raw in msg.status:
            self._check_arm_report(raw)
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
            reports.append(DriveReport(status.name, values[names.DRIVE_STATE_KEY],
                                       None if resets is None else ResetCount.parse(resets)))
        self.perform(self.core.drive_reported(reports, self.now_s()))

    def on_joints(self, msg: JointState) -> None:
        try:
            joints = joint_state_from_msg(msg, expected_names=self.joint_names, now_ns=None)
        except ContractError as err:
            self.get_logger().warning(f'joint state ignored: {err}', throttle_duration_sec=5.0)
            return
        outcome = self.core.joint_state(joints.position, joints.stamp_ns, self.now_s())
        self.perform(outcome.actions)  # a refusal is logged there, an encoder fault stops

    def on_pose(self, msg: PoseStamped) -> None:
        try:
            pose = pose_from_msg(msg, now_ns=None)
        except ContractError as err:
            self.get_logger().warning(f'table-top pose ignored: {err}', throttle_duration_sec=5.0)
            return
        outcome = self.core.table_top_pose(pose.matrix, pose.stamp_ns, self.now_s())
        self.perform(outcome.actions)

    def on_request(self, msg: TransformStamped) -> None:
        now_ns = self.now_ns()
        try:
            request = transform_from_msg(msg, now_ns=now_ns, max_age_s=self.p['max_request_age_s'])
        except ContractError as err:
            raw = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            self.perform(self.core.invalid_request(str(err), raw, self.now_s()))
            return
        self.perform(self.core.request(request.matrix, request.stamp_ns, self.now_s()))

    def on_tumour(self, msg: PointStamped) -> None:
        """A tumour position: checked (stamp, plausibility) before it reaches the forecast.
        Refusals are counted and summarized on /diagnostics every second."""
        try:
            point = point_from_msg(msg, now_ns=None)
        except ContractError as err:
            self.perform(self.core.tumour_malformed(str(err), self.now_s()))
            return
        self.perform(self.core.tumour_position(point.vector_m, point.stamp_ns, self.now_s()))

    # ------------------------------------------------------------ diagnostics

    def publish_tumour_summary(self) -> DiagnosticStatus:
        """The refusals of the last second, by kind, and in all: never silenced."""
        gate = self.core.gate
        recent = gate.counts.take_recent()
        values = {'accepted': str(gate.accepted), 'refused': str(gate.counts.count),
                  **{f'refused.{k.value}': str(v) for k, v in gate.counts.total.items()},
                  **{f'refused_last_s.{k.value}': str(v) for k, v in recent.items()}}
        if recent:
            summary = ', '.join(f'{v} {k.value}' for k, v in recent.items())
            message = f'refused in the last second: {summary}; last: {gate.counts.last_reason}'
            self.get_logger().warning(f'tumour positions {message}')
        else:
            message = f'{gate.accepted} accepted, {gate.counts.count} refused in all'
        return status_to_msg(Status(Level.WARN if recent else Level.OK, StatusName.TUMOUR_INPUT,
                                    message, self.model, values))

    def state_values(self) -> dict[str, str]:
        """What the controller believes of the couch's state (plausibility.py)."""
        states, poses = self.core.states, self.core.poses
        return {'states_accepted': str(states.accepted), 'states_refused': str(states.refused),
                'state_faults': str(states.faults),
                'last_state_refusal': states.last_refusal or '',
                'state_confirmed': str(self.core.state_unconfirmed is None).lower(),
                'state_unconfirmed': self.core.state_unconfirmed or '',
                'poses_accepted': str(poses.accepted), 'poses_refused': str(poses.refused),
                'poses_unpaired': str(poses.unpaired),
                'last_pose_refusal': poses.last_refusal or ''}

    def publish_diagnostics(self) -> None:
        ex = self.core
        sup = ex.supervisor
        values = {'state': sup.state.value, 'reason': sup.reason,
                  'accepted': str(ex.accepted), 'rejected': str(ex.rejected),
                  'tracking_lag_s': f'{ex.tracking.lag_s:.3f}',
                  'drive_ready': str(ex.drive_ready).lower(),
                  'drive_reports': str(ex.drive_state),
                  'realtime': self.realtime.describe(),
                  'armed': str(self.armed).lower(),
                  'arms_sent': str(self.arms.sent),
                  'arm_press': str(self.press),
                  'commander_conflict': self.conflict,
                  # Why every true is refused until a false (the enable lapsed), or ''.
                  'enable_lapsed': sup.lapsed or '',
                  **self.state_values()}
        response = ex.tracking.compensation
        if response is not None:
            # The identified couch response, per axis (lateral, longitudinal, vertical).
            values['tracking_response_t1_s'] = ' '.join(f'{v:.3f}' for v in response.t1_s)
            values['tracking_response_t2_s'] = ' '.join(f'{v:.3f}' for v in response.t2_s)
            values['tracking_response_delay_s'] = ' '.join(f'{v:.3f}' for v in response.delay_s)
        guard = ex.tracking.guard
        if guard is not None:
            # The share of the prediction's correction commanded, per axis (1: all of it).
            values['tracking_guard_weight'] = ' '.join(f'{v:.2f}' for v in guard.weight)
        predictor = ex.tracking.predictor
        if isinstance(predictor, AdaptivePredictor):
            values['tracking_weights'] = ' '.join(
                f'{n}={w:.2f}' for n, w in zip(predictor.names, predictor.weights))
            values['tracking_glitches'] = str(predictor.glitches)
        level = Level.ERROR if sup.state in (MotionState.FAULT, MotionState.ESTOP) else Level.OK
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status_to_msg(Status(level, StatusName.MOTION, sup.reason, self.model,
                                             values)), self.publish_tumour_summary()]
        self.diag_pub.publish(array)


def main(args: Sequence[str] | None = None) -> int:
    return run_node(ControllerNode, args, HELP)


if __name__ == '__main__':
    raise SystemExit(main())
