"""``couch_bridge``: the suite's topics on one side, a couch controller on a serial line on the other.

    couch_bridge --ros-args -p port:=/dev/ttyUSB0 [-p baud:=115200] [-p model:=hexapod]
                 [-p status_rate_hz:=100]

Speaks exactly what the plant node speaks, so that the controller cannot tell them apart:
takes ``/couch/setpoint`` and ``/couch/reference_pose`` and sends SETPOINT and POSE commands
(the device converts poses itself, as the couch's internal controller does); publishes ``/couch/joint_states`` and
``/couch/table_top_pose`` from the device's status stream; serves ``/couch/drive/stop``,
``/couch/drive/estop`` and ``/couch/drive/reset`` (reset also re-enables the drives; each waits
for the device's answer without holding the executor up). Input is
validated by couch_interfaces first, then range-checked as it is encoded (a value beyond an
int32 of µm or µrad, say); a refusal (here or a NACK from the device) is counted, logged
and reported on ``/diagnostics``, nothing is sent, and the couch holds. A reset within
``estop_reset_hold_s`` of an e-stop is refused (``couch_interfaces.estop.EstopLatch``).
``/diagnostics`` carries the link state (connecting, connected, degraded, lost), the
device's state and a recent refusal (``couch_bridge.health``), at every change of either
and every second; on a lost link it sends STOP when it still can, reports a fault, keeps
running and shakes hands again when the device returns.

A status is published only if the couch could have sent it (``couch_bridge.plausibility``):
its positions no further from the last accepted status's than the joints' speed limits
(the couch model's, 1.5 times) allow in the time between the device's stamps, and stamped
after it. A refused status is counted (``statuses_refused_implausible``,
``statuses_refused_out_of_order``) and reported with its reason (``last_status_refusal``);
its state and fault bits are still taken (a refusal of positions must not hide an e-stop).
Ten refused in a row are a device fault: ERROR on ``/diagnostics`` and STOP to the device,
as on a lost link (the bridge no longer sees the couch); it ends with the first status
consistent with the last accepted one, and a new handshake or a reset of the drive that
goes through starts the check again from the next status.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Sequence

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.exceptions import InvalidHandle
from rclpy.task import Future
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from couch_bridge.device_clock import DeviceClock
from couch_bridge.driver import Command, CouchDriver, LinkState, Result
from couch_bridge.errors import ProtocolError
from couch_bridge.health import DEVICE_LEVELS, bridge_health, drive_state
from couch_bridge.messages import (
    STATUS_RATE_MAX_HZ,
    STATUS_RATE_MIN_HZ,
    DeviceState,
    Status,
    T,
    joints_payload,
    pose_payload,
)
from couch_bridge.plausibility import MotionCheck
from couch_interfaces import names, qos
from couch_interfaces.collector import freeze_startup_heap
from couch_interfaces.conversions import (
    JointSample,
    Level,
    StampedTransform,
    joint_state_from_msg,
    joint_state_to_msg,
    pose_from_msg,
    pose_to_msg,
    status_to_msg,
)
from couch_interfaces.conversions import Status as DiagStatus
from couch_interfaces.drive_arm import ROOM_KEY_PARAMETER, DriveGate, read_room_key
from couch_interfaces.drive_resets import ResetCount
from couch_interfaces.errors import ContractError
from couch_interfaces.estop import DEFAULT_HOLD_S, EstopLatch
from couch_interfaces.node_support import (
    CouchNode,
    declare_parameters,
    publish_unless_shut_down,
    run_node,
)
from couch_interfaces.params import NodeHelp, ParameterSpec
from couch_interfaces.realtime import realtime_parameters, request_from_parameters
from couch_kinematics.errors import KinematicsError
from couch_kinematics.models import load_model

#: How long a drive service waits for each answer of the device, s (the driver gives up on a
#: command after its retries, 1.35 s).
ANSWER_WAIT_S = 1.0


def _status_rate_problem(rate_hz: int) -> str | None:
    """None for 0 (the device's default) or a rate the protocol carries."""
    if rate_hz == 0 or STATUS_RATE_MIN_HZ <= rate_hz <= STATUS_RATE_MAX_HZ:
        return None
    return 'outside the rates the protocol carries'


PARAMETERS = (
    ParameterSpec('port', '', 'serial port path or pyserial URL of the couch controller',
                  required=True, example='/dev/ttyUSB0'),
    ParameterSpec('baud', 115200, 'line rate', unit='baud', exclusive_minimum=0),
    ParameterSpec('model', 'hexapod', 'couch model (the joint names of the topics); a device '
                  'of another model is refused at the handshake', choices=names.MODEL_NAMES),
    ParameterSpec('geometry_file', '', 'couch geometry YAML, with the joints\' speed limits '
                  'by which statuses are judged (empty: the packaged one; the controller\'s)'),
    ParameterSpec('device_id', '', 'the device id (serial number) of the couch to drive; '
                  'empty: the first device that answers, and after a reconnect only that one'),
    ParameterSpec('status_rate_hz', 0, 'status stream rate asked of the device after each '
                  'handshake (0: the device default)', unit='Hz',
                  check=_status_rate_problem,
                  allowed=f'0, or {STATUS_RATE_MIN_HZ} to {STATUS_RATE_MAX_HZ}'),
    ParameterSpec('max_command_age_s', 0.5, 'oldest accepted setpoint or pose reference stamp',
                  unit='s', exclusive_minimum=0.0),
    ParameterSpec('estop_reset_hold_s', DEFAULT_HOLD_S, 'a /couch/drive/reset this soon after '
                  'an e-stop is refused: the e-stop must be released this long, as a '
                  'released-button check would have it', unit='s', minimum=0.0),
    ParameterSpec('refusal_report_s', 5.0, 'a refused command keeps /diagnostics at WARN this '
                  'long after the latest refusal (the counts stay)', unit='s',
                  exclusive_minimum=0.0),
    ROOM_KEY_PARAMETER,
    *realtime_parameters('serial I/O thread'),
)

HELP = NodeHelp(
    'couch_bridge',
    'The suite\'s topics on one side, a couch controller on a serial line on the other '
    '(PROTOCOL.md): takes /couch/setpoint and /couch/reference_pose and sends SETPOINT and '
    'POSE commands, publishes /couch/joint_states and /couch/table_top_pose from the '
    'device\'s status stream, and serves /couch/drive/stop, /couch/drive/estop and '
    '/couch/drive/reset, exactly as the plant node does. A command with a value the protocol '
    'cannot carry is refused, never sent; a reset right after an e-stop is refused. A status '
    'whose positions imply joints faster than 1.5 times their limits by the device\'s stamps, '
    'or stamped out of order, is refused (not published), counted and reported; ten in a row '
    'are a device fault, and the bridge stops the couch. '
    'Refusals, the link state (connecting, connected, degraded, lost) and the device state '
    'go to /diagnostics; on a lost link it sends STOP when it can and shakes hands again '
    'when the device returns.',
    PARAMETERS,
    'couch_bridge --ros-args -p port:=/dev/ttyUSB0 -p baud:=921600 -p model:=hexapod',
)


class BridgeNode(CouchNode):
    def __init__(self) -> None:
        super().__init__('couch_bridge')
        p = declare_parameters(self, PARAMETERS)
        port, baud, rate = p['port'], int(p['baud']), p['status_rate_hz']
        self.model = p['model']
        self.max_age_s = float(p['max_command_age_s'])
        self.refusal_report_s = p['refusal_report_s']
        self.joint_names = names.joint_names(self.model)
        try:
            kinematics = load_model(self.model, p['geometry_file'] or None)
        except (KinematicsError, OSError) as err:
            raise ContractError(f'couch_bridge parameters: {err}') from err
        # Statuses the couch could not have sent are refused (judged in the driver's thread;
        # the counts and the last reason are read here for /diagnostics).
        self.motion = MotionCheck(kinematics.velocity_limits, kinematics.joint_names,
                                  kinematics.joint_units)
        self.reseed = False  # a reset went through: the next status seeds the check
        self.status_refusals: deque[str] = deque()  # log lines, to the node's thread
        self.last_status_refusal_s: float | None = None  # monotonic
        self.status_stops = 0  # STOPs sent for a run of refused statuses
        self.status_fault_shown = False  # the last /diagnostics said the stream is a fault
        key = read_room_key(p['room_key_file'])  # refused if others can read it
        self.refused = 0
        self.last_refusal = ''
        self.last_refusal_s: float | None = None  # monotonic
        self.refusal_shown = False
        self.latch = EstopLatch(p['estop_reset_hold_s'])
        self.resets = ResetCount.start()  # reported beside the drive state
        # A reset was taken: the count goes up with the device's next status, so that no
        # report with the new count shows the device's state from before the reset.
        self.reset_taken = False
        # Device state changes, from the driver's thread to the node's (deque: thread-safe),
        # with the reset count at each.
        self.seen_device: tuple[DeviceState, int] | None = None
        self.device_changes: deque[tuple[DeviceState, int, ResetCount]] = deque()
        self.enabled = False
        self.state_pub = self.create_publisher(JointState, names.TOPIC_JOINT_STATES, qos.STATE)
        self.pose_pub = self.create_publisher(PoseStamped, names.TOPIC_TABLE_TOP_POSE, qos.STATE)
        self.diag_pub = self.create_publisher(DiagnosticArray, names.TOPIC_DIAGNOSTICS, qos.STATE)
        self.create_subscription(JointState, names.TOPIC_SETPOINT, self.on_setpoint, qos.COMMAND)
        self.create_subscription(PoseStamped, names.TOPIC_REFERENCE_POSE, self.on_pose, qos.COMMAND)
        # The drive services are coroutines that await the device's answer (rclpy runs each
        # as a task): the executor serves topics, timers and the other services meanwhile.
        # Their group lets them overlap each other and what is in the default group; a task
        # in a mutually exclusive group would hold that group until its answer came. The
        # driver's I/O thread wakes the executor for an answer through ``answered``; the
        # futures are completed here, in the executor's thread (``deliver_results``).
        drive_services = ReentrantCallbackGroup()
        # The e-stop first: rclpy's executor serves the services that are ready at once in
        # the order they were created, so an e-stop never waits behind a stop or a reset
        # that arrived with it (the race bench saw the plant node's wait behind two stops);
        # it no longer waits behind one that waits for its answer either.
        self.create_service(Trigger, names.SERVICE_DRIVE_ESTOP, self.on_estop,
                            callback_group=drive_services)
        self.create_service(Trigger, names.SERVICE_DRIVE_STOP, self.on_stop,
                            callback_group=drive_services)
        self.create_service(Trigger, names.SERVICE_DRIVE_RESET, self.on_reset,
                            callback_group=drive_services)
        # Setpoints and references go to the device only while the operator's controller
        # arms this drive; when its arm ends, the device stops (STOP: decelerate at its
        # limits and hold) until the controller resets the drive on the next press.
        self.gate = DriveGate(self, key, self.on_arm_lapse)
        self.waits: list[tuple[Command, float, Future]] = []  # (command, deadline, result)
        self.answered = self.create_guard_condition(self.deliver_results)
        self.halts = 0  # stops and e-stops asked for (a reset does not enable after one)
        self.changes: list[tuple[LinkState, str]] = []
        # The device's time of each status, as host time (its arrival can be late).
        self.device_clock = DeviceClock()
        self.driver = CouchDriver(port, baud, status_rate_hz=rate or None,
                                  on_status=self.on_status, on_state=self.on_link_change,
                                  model=self.model, device_id=p['device_id'] or None,
                                  realtime=request_from_parameters(p))
        self.pending: list[tuple[str, Command]] = []
        self.realtime_reported = False
        self.create_timer(0.02, self.on_tick)
        self.create_timer(1.0, self.publish_diagnostics)
        self.report_to_new_subscribers(self.diag_pub, self.publish_diagnostics)
        freeze_startup_heap()  # the collector never walks the start-up heap in the I/O loop
        self.driver.start()
        self.get_logger().info(f'bridge to {port} at {baud} baud, {self.model} joints')

    # -- device → ROS
    def on_link_change(self, state: LinkState, reason: str) -> None:
        """From the driver's thread: a new link may be to another device, with another
        clock."""
        if state is LinkState.CONNECTING:
            self.device_clock.reset()
            self.motion.reseed()  # its first status is taken as it is
        self.changes.append((state, reason))

    def on_status(self, status: Status) -> None:
        """From the driver's thread: publish the couch's state (rclpy publishers are
        thread-safe), stamped when the device measured it, if the couch could have sent
        it; nothing once a stop signal has shut the context down."""
        arrival_ns = self.get_clock().now().nanoseconds
        if self.reset_taken:
            self.reset_taken, self.resets = False, self.resets.taken()
        if (status.state, status.faults) != self.seen_device:
            self.seen_device = (status.state, status.faults)
            self.device_changes.append((status.state, status.faults, self.resets))
        if status.positions.size != len(self.joint_names):
            return
        if self.reseed:
            self.reseed = False
            self.motion.reseed()
        judged = self.motion.judge(status.time_us, status.positions)
        if not judged.accepted:
            # Told in the node's thread: the first of a run, and the one that makes it a
            # fault, are logged; each is counted and on /diagnostics.
            if self.motion.consecutive_refusals == 1 or judged.fault_began:
                self.status_refusals.append(judged.reason)
            self.last_status_refusal_s = time.monotonic()
            return
        # Only statuses taken feed the clock's estimate (a refused one's stamp may be the lie).
        stamp = self.device_clock.stamp_ns(status.time_us, arrival_ns)
        if not publish_unless_shut_down(self, self.state_pub, joint_state_to_msg(JointSample(
                self.joint_names, status.positions, status.velocities, None, stamp))):
            return
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_rotvec(status.rotvec_rad).as_matrix()
        pose[:3, 3] = status.translation_m
        publish_unless_shut_down(self, self.pose_pub,
                                 pose_to_msg(StampedTransform.from_matrix(pose, stamp)))

    # -- ROS → device
    def refuse(self, what: str, err: object) -> None:
        self.refused += 1
        self.last_refusal = f'{what} refused: {err}'
        self.last_refusal_s = time.monotonic()
        self.get_logger().warning(f'{self.last_refusal}; the couch holds')
        self.publish_diagnostics()

    def send(self, ftype: T, payload: bytes, what: str) -> None:
        if self.driver.state not in (LinkState.CONNECTED, LinkState.DEGRADED):
            self.refuse(what, f'link {self.driver.state.value}')
            return
        try:
            cmd = self.driver.command(ftype, payload)
        except ProtocolError as err:  # a payload too long for a frame
            self.refuse(what, err)
            return
        self.pending.append((what, cmd))

    def on_setpoint(self, msg: JointState) -> None:
        try:
            sample = joint_state_from_msg(msg, expected_names=self.joint_names,
                                          now_ns=self.get_clock().now().nanoseconds,
                                          max_age_s=self.max_age_s)
        except ContractError as err:
            self.refuse('setpoint', err)
            return
        try:  # what the protocol cannot carry (beyond ±2147 m or rad, say) is not sent
            payload = joints_payload(sample.position)
        except ProtocolError as err:
            self.refuse('setpoint', err)
            return
        unarmed = self.gate.refusal(names.TOPIC_SETPOINT)
        if unarmed is not None:
            self.refuse('setpoint', unarmed)
            return
        # Joint limits are the device's to check: it refuses with NACK 4, reported here.
        self.send(T.SETPOINT, payload, 'setpoint')

    def on_pose(self, msg: PoseStamped) -> None:
        try:
            pose = pose_from_msg(msg, now_ns=self.get_clock().now().nanoseconds,
                                 max_age_s=self.max_age_s)
        except ContractError as err:
            self.refuse('pose reference', err)
            return
        try:
            payload = pose_payload(pose.translation_m, pose.rotation.as_rotvec())
        except ProtocolError as err:
            self.refuse('pose reference', err)
            return
        unarmed = self.gate.refusal(names.TOPIC_REFERENCE_POSE)
        if unarmed is not None:
            self.refuse('pose reference', unarmed)
            return
        # The couch converts pose references itself (its internal controller's reference
        # conversion, Jöhl et al. Fig. 4): the device answers NACK 4 for an unreachable pose.
        self.send(T.POSE, payload, 'pose reference')

    def on_arm_lapse(self, reason: str) -> None:
        """The drive's arm ended: the device stops at its limits and holds."""
        self.get_logger().info(reason)
        if self.driver.state in (LinkState.CONNECTED, LinkState.DEGRADED):
            self.halts += 1  # a reset and enable under way do not enable after it
            self.driver.command(T.STOP)
        self.publish_diagnostics()

    # -- drive services: coroutines, completed from the driver's thread through a guard
    def _wake_for_result(self, _command: Command) -> None:
        """From the driver's I/O thread: a command ended; the executor delivers its result."""
        try:
            self.answered.trigger()
        except InvalidHandle:
            pass  # the node is being destroyed: nobody waits any more

    def deliver_results(self) -> None:
        """In the executor's thread (the guard condition, and each tick for the deadlines):
        complete the waits whose command ended, and those past their deadline with None."""
        now_s = time.monotonic()
        waiting = []
        for command, deadline_s, future in self.waits:
            if command.done:
                future.set_result(command.result)
            elif now_s >= deadline_s:
                future.set_result(None)
            else:
                waiting.append((command, deadline_s, future))
        self.waits = waiting

    async def result_of(self, command: Command, timeout_s: float = ANSWER_WAIT_S) -> Result | None:
        """The command's result, None if it has none within ``timeout_s`` (within a tick);
        the executor serves other callbacks meanwhile."""
        if command.done:
            return command.result
        future = Future()
        self.waits.append((command, time.monotonic() + timeout_s, future))
        command.add_done_callback(self._wake_for_result)
        result: Result | None = await future
        return result

    async def _call(self, ftype: T, response: Trigger.Response, *then: T) -> Trigger.Response:
        """Send ``ftype`` (queued before the first wait), then each of ``then`` while the
        answers are ACKs; a stop or an e-stop asked for meanwhile ends the chain."""
        halts = self.halts
        result = await self.result_of(self.driver.command(ftype))
        for more in then:
            if result is None or not result.ok:
                break
            if self.halts != halts:
                response.success = False
                response.message = (f'{ftype.name.lower()}: {result}; no {more.name.lower()}: '
                                    f'a stop or an e-stop came meanwhile (link {self.driver.state.value})')
                return response
            result = await self.result_of(self.driver.command(more, b'\x01' if more is T.ENABLE else b''))
        response.success = result is not None and result.ok
        response.message = f'{ftype.name.lower()}: {result or "no answer"} (link {self.driver.state.value})'
        return response

    async def on_stop(self, _req: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.halts += 1
        return await self._call(T.STOP, response)

    async def on_estop(self, _req: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        # No check stands in an e-stop's way: the latch only notes the time.
        self.halts += 1
        self.latch.estop(time.monotonic())
        return await self._call(T.ESTOP, response)

    async def on_reset(self, _req: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        was_latched = self.latch.latched
        ok, why = self.latch.reset(time.monotonic())
        if not ok:
            self.refuse('reset', why)
            response.success, response.message = False, f'reset refused: {why}'
            return response
        if was_latched:
            self.get_logger().info(why)
        latest = self.driver.latest
        if latest is not None and latest.state is DeviceState.ENABLED:
            response.success, response.message = True, 'device enabled: nothing to reset'
        else:
            await self._call(T.RESET, response, T.ENABLE)
        self.reset_taken = self.reset_taken or response.success
        # A reset of the drive is where a device faulted by its statuses is believed again.
        self.reseed = self.reseed or response.success
        return response

    # -- link supervision
    def on_tick(self) -> None:
        policy = self.driver.realtime_policy
        if policy is not None and not self.realtime_reported:
            self.realtime_reported = True
            for problem in policy.problems:
                self.get_logger().warning(f'serial I/O thread: {problem}')
        while self.changes:
            state, reason = self.changes.pop(0)
            if state is LinkState.LOST:
                self.get_logger().error(f'link {state.value}: {reason}')
            else:
                self.get_logger().info(f'link {state.value}: {reason}')
            if state is LinkState.CONNECTED and not self.enabled:
                self.enabled = True
                self.driver.command(T.ENABLE, b'\x01')
            if state is LinkState.LOST:
                self.driver.command(T.STOP)  # goes if the port still takes bytes
                self.enabled = False
            self.publish_diagnostics((state, reason))
        while self.device_changes:
            device, faults, resets = self.device_changes.popleft()
            if device is DeviceState.ESTOPPED and not self.latch.latched:
                self.latch.estop(time.monotonic())  # an e-stop of the device's own
            text = f'device {device.name.lower()}, fault bits 0x{faults:04x}'
            level = DEVICE_LEVELS[device]
            if level is Level.ERROR:
                self.get_logger().error(text)
            elif level is Level.WARN:
                self.get_logger().warning(text)
            else:
                self.get_logger().info(text)
            self.publish_diagnostics(device=(device, faults), resets=resets)
        self.report_status_refusals()
        if self.status_fault_shown and not self.motion.faulted:
            self.publish_diagnostics()  # the run of refusals ended: said now, not in a second
        if self.refusal_shown and self.last_refusal_s is not None and \
                time.monotonic() - self.last_refusal_s >= self.refusal_report_s:
            self.publish_diagnostics()  # the refusal ages out of the level now, not in a second
        still = []
        for what, cmd in self.pending:
            if not cmd.done:
                still.append((what, cmd))
            elif not cmd.ok:
                self.refuse(what, f'device: {cmd.result}')
        self.pending = still[-200:]
        self.deliver_results()  # the deadlines of the drive services' waits

    def status_fault(self) -> str:
        """What makes the status stream a device fault now, empty if nothing does."""
        m = self.motion
        if not m.faulted:
            return ''
        return (f'device fault: {m.consecutive_refusals} statuses in a row refused, none '
                f'published; the last: {m.last_reason}')

    def report_status_refusals(self) -> None:
        """In the node's thread: log the refused statuses the driver's thread noted, stop
        the couch when they make a fault, and report both on /diagnostics."""
        if not self.status_refusals:
            return
        while self.status_refusals:
            reason = self.status_refusals.popleft()
            self.get_logger().warning(f'status refused: {reason}; not published')
        fault = self.status_fault()
        if fault and self.motion.faults > self.status_stops:
            self.status_stops = self.motion.faults
            # As on a lost link: the bridge no longer sees the couch, and nobody should
            # command it blind.
            if self.driver.state in (LinkState.CONNECTED, LinkState.DEGRADED):
                self.halts += 1  # a reset and enable under way do not enable after it
                self.driver.command(T.STOP)
                fault += '; STOP sent'
            self.get_logger().error(fault)
        self.publish_diagnostics()

    def publish_diagnostics(self, link: tuple[LinkState, str] | None = None,
                            device: tuple[DeviceState, int] | None = None,
                            resets: ResetCount | None = None) -> None:
        """Publish the bridge's status; ``link`` (state, reason), ``device`` (state, fault
        bits) and ``resets`` (the reset count when that device state came) are changes to
        report, the driver's present ones otherwise."""
        d = self.driver
        state, reason = link if link is not None else (d.state, d.reason)
        latest = d.latest
        if device is None and latest is not None:
            device = (latest.state, latest.faults)
        now_s = time.monotonic()
        m = self.motion
        fault = self.status_fault()
        self.status_fault_shown = bool(fault)
        health = bridge_health(
            state, reason, None if device is None else device[0],
            0 if device is None else device[1], self.last_refusal,
            None if self.last_refusal_s is None else now_s - self.last_refusal_s,
            self.refusal_report_s, m.last_reason,
            None if self.last_status_refusal_s is None else now_s - self.last_status_refusal_s,
            fault)
        self.refusal_shown = health.refusal_shown
        s = d.stats
        values = {'link': state.value, 'reason': reason, 'sent': str(s.sent),
                  'retries': str(s.retries), 'acks': str(s.acks), 'nacks': str(s.nacks),
                  'timeouts': str(s.timeouts), 'statuses': str(s.statuses),
                  'bad_frames': str(s.bad_frames), 'reconnects': str(s.reconnects),
                  'refused': str(self.refused), 'last_refusal': self.last_refusal,
                  'statuses_refused_implausible': str(m.refused_implausible),
                  'statuses_refused_out_of_order': str(m.refused_out_of_order),
                  'status_faults': str(m.faults), 'last_status_refusal': m.last_reason,
                  'estop_latched': str(self.latch.latched).lower(),
                  'realtime': d.realtime_policy.describe() if d.realtime_policy else 'starting',
                  names.DRIVE_STATE_KEY: drive_state(
                      state, None if device is None else device[0]).value,
                  names.DRIVE_RESETS_KEY: str(resets or self.resets),
                  **self.gate.values()}
        if device is not None:
            values['device_state'] = device[0].name.lower()
            values['device_faults'] = str(device[1])
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status_to_msg(DiagStatus(health.level, 'couch_bridge', health.message,
                                                 d.identity.identity if d.identity else '',
                                                 values))]
        self.diag_pub.publish(array)

    def destroy_node(self) -> None:
        self.driver.close()
        super().destroy_node()


def main(args: Sequence[str] | None = None) -> int:
    return run_node(BridgeNode, args, HELP)


if __name__ == '__main__':
    raise SystemExit(main())
