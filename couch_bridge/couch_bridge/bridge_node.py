"""``couch_bridge``: the suite's topics on one side, a couch controller on a serial line on the other.

    couch_bridge --ros-args -p port:=/dev/ttyUSB0 [-p baud:=115200] [-p model:=hexapod]
                 [-p status_rate_hz:=100]

Speaks exactly what the plant node speaks, so that the controller cannot tell them apart:
takes ``/couch/setpoint`` and ``/couch/reference_pose`` and sends SETPOINT and POSE commands
(the device converts poses itself, as the couch's internal controller does); publishes ``/couch/joint_states`` and
``/couch/table_top_pose`` from the device's status stream; serves ``/couch/drive/stop``,
``/couch/drive/estop`` and ``/couch/drive/reset`` (reset also re-enables the drives). Input is
validated by couch_interfaces first; a refusal (here or a NACK from the device) is logged
and reported on ``/diagnostics``, and the couch holds. The link state (connecting,
connected, degraded, lost) goes to ``/diagnostics`` at every change and every second; on a
lost link it sends STOP when it still can, reports a fault, keeps running and
shakes hands again when the device returns.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from couch_bridge.driver import CouchDriver, LinkState
from couch_bridge.messages import DeviceState, Status, T, joints_payload, pose_payload
from couch_interfaces import names, qos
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
from couch_interfaces.errors import ContractError
from couch_interfaces.node_support import declare_parameters, publish_unless_shut_down, run_node
from couch_interfaces.params import NodeHelp, ParameterSpec

PARAMETERS = (
    ParameterSpec('port', '', 'serial port path or pyserial URL of the couch controller',
                  required=True, example='/dev/ttyUSB0'),
    ParameterSpec('baud', 115200, 'line rate', unit='baud', exclusive_minimum=0),
    ParameterSpec('model', 'hexapod', 'couch model (the joint names of the topics)',
                  choices=names.MODEL_NAMES),
    ParameterSpec('status_rate_hz', 0, 'status stream rate asked of the device (0: the '
                  'device default)', unit='Hz', minimum=0, maximum=1000),
    ParameterSpec('max_command_age_s', 0.5, 'oldest accepted setpoint or pose reference stamp',
                  unit='s', exclusive_minimum=0.0),
)

HELP = NodeHelp(
    'couch_bridge',
    'The suite\'s topics on one side, a couch controller on a serial line on the other '
    '(PROTOCOL.md): takes /couch/setpoint and /couch/reference_pose and sends SETPOINT and '
    'POSE commands, publishes /couch/joint_states and /couch/table_top_pose from the '
    'device\'s status stream, and serves /couch/drive/stop, /couch/drive/estop and '
    '/couch/drive/reset, exactly as the plant node does. Refusals and the link state '
    '(connecting, connected, degraded, lost) go to /diagnostics; on a lost link it sends STOP '
    'when it can and shakes hands again when the device returns.',
    PARAMETERS,
    'couch_bridge --ros-args -p port:=/dev/ttyUSB0 -p baud:=921600 -p model:=hexapod',
)


class BridgeNode(Node):
    def __init__(self) -> None:
        super().__init__('couch_bridge')
        p = declare_parameters(self, PARAMETERS)
        port, baud, rate = p['port'], int(p['baud']), int(p['status_rate_hz'])
        self.model = p['model']
        self.max_age_s = float(p['max_command_age_s'])
        self.joint_names = names.joint_names(self.model)
        self.refused = 0
        self.last_refusal = ''
        self.enabled = False
        self.state_pub = self.create_publisher(JointState, names.TOPIC_JOINT_STATES, qos.STATE)
        self.pose_pub = self.create_publisher(PoseStamped, names.TOPIC_TABLE_TOP_POSE, qos.STATE)
        self.diag_pub = self.create_publisher(DiagnosticArray, names.TOPIC_DIAGNOSTICS, qos.STATE)
        self.create_subscription(JointState, names.TOPIC_SETPOINT, self.on_setpoint, qos.COMMAND)
        self.create_subscription(PoseStamped, names.TOPIC_REFERENCE_POSE, self.on_pose, qos.COMMAND)
        self.create_service(Trigger, names.SERVICE_DRIVE_STOP, self.on_stop)
        self.create_service(Trigger, names.SERVICE_DRIVE_ESTOP, self.on_estop)
        self.create_service(Trigger, names.SERVICE_DRIVE_RESET, self.on_reset)
        self.changes: list[tuple[LinkState, str]] = []
        self.driver = CouchDriver(port, baud, status_rate_hz=rate or None,
                                  on_status=self.on_status,
                                  on_state=lambda s, r: self.changes.append((s, r)))
        self.pending: list = []
        self.create_timer(0.02, self.on_tick)
        self.create_timer(1.0, self.publish_diagnostics)
        self.driver.start()
        self.get_logger().info(f'bridge to {port} at {baud} baud, {self.model} joints')

    # -- device → ROS
    def on_status(self, status: Status) -> None:
        """From the driver's thread: publish the couch's state (rclpy publishers are
        thread-safe); nothing once a stop signal has shut the context down."""
        stamp = self.get_clock().now().nanoseconds
        if status.positions.size != len(self.joint_names):
            return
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
        self.get_logger().warning(f'{self.last_refusal}; the couch holds')
        self.publish_diagnostics()

    def send(self, ftype: T, payload: bytes, what: str) -> None:
        if self.driver.state not in (LinkState.CONNECTED, LinkState.DEGRADED):
            self.refuse(what, f'link {self.driver.state.value}')
            return
        self.pending.append((what, self.driver.command(ftype, payload)))

    def on_setpoint(self, msg: JointState) -> None:
        try:
            sample = joint_state_from_msg(msg, expected_names=self.joint_names,
                                          now_ns=self.get_clock().now().nanoseconds,
                                          max_age_s=self.max_age_s)
        except ContractError as err:
            self.refuse('setpoint', err)
            return
        # Joint limits are the device's to check: it refuses with NACK 4, reported here.
        self.send(T.SETPOINT, joints_payload(sample.position), 'setpoint')

    def on_pose(self, msg: PoseStamped) -> None:
        try:
            pose = pose_from_msg(msg, now_ns=self.get_clock().now().nanoseconds,
                                 max_age_s=self.max_age_s)
        except ContractError as err:
            self.refuse('pose reference', err)
            return
        # The couch converts pose references itself (its internal controller's reference
        # conversion, Jöhl et al. Fig. 4): the device answers NACK 4 for an unreachable pose.
        self.send(T.POSE, pose_payload(pose.translation_m, pose.rotation.as_rotvec()),
                  'pose reference')

    def _call(self, ftype: T, response: Trigger.Response, *then: T) -> Trigger.Response:
        cmd = self.driver.command(ftype)
        outcome = cmd.wait(1.0)
        for more in then:
            if outcome == 'ack':
                outcome = self.driver.command(more, b'\x01' if more is T.ENABLE else b'').wait(1.0)
        response.success = outcome == 'ack'
        response.message = f'{ftype.name.lower()}: {outcome or "no answer"} (link {self.driver.state.value})'
        return response

    def on_stop(self, _req: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        return self._call(T.STOP, response)

    def on_estop(self, _req: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        return self._call(T.ESTOP, response)

    def on_reset(self, _req: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        latest = self.driver.latest
        if latest is not None and latest.state is DeviceState.ENABLED:
            response.success, response.message = True, 'device enabled: nothing to reset'
            return response
        return self._call(T.RESET, response, T.ENABLE)

    # -- link supervision
    def on_tick(self) -> None:
        while self.changes:
            state, reason = self.changes.pop(0)
            level = {LinkState.CONNECTED: Level.OK, LinkState.CONNECTING: Level.WARN,
                     LinkState.DEGRADED: Level.WARN, LinkState.LOST: Level.ERROR}[state]
            if level is Level.ERROR:
                self.get_logger().error(f'link {state.value}: {reason}')
            else:
                self.get_logger().info(f'link {state.value}: {reason}')
            if state is LinkState.CONNECTED and not self.enabled:
                self.enabled = True
                self.driver.command(T.ENABLE, b'\x01')
            if state is LinkState.LOST:
                self.driver.command(T.STOP)  # goes if the port still takes bytes
                self.enabled = False
            self.publish_diagnostics(level)
        still = []
        for what, cmd in self.pending:
            if not cmd.done.is_set():
                still.append((what, cmd))
            elif cmd.outcome != 'ack':
                self.refuse(what, f'device: {cmd.outcome}')
        self.pending = still[-200:]

    def publish_diagnostics(self, level: Level | None = None) -> None:
        d = self.driver
        if level is None:
            level = {LinkState.CONNECTED: Level.OK, LinkState.DEGRADED: Level.WARN,
                     LinkState.CONNECTING: Level.WARN, LinkState.LOST: Level.ERROR}[d.state]
        s = d.stats
        values = {'link': d.state.value, 'reason': d.reason, 'sent': str(s.sent),
                  'retries': str(s.retries), 'acks': str(s.acks), 'nacks': str(s.nacks),
                  'timeouts': str(s.timeouts), 'statuses': str(s.statuses),
                  'bad_frames': str(s.bad_frames), 'reconnects': str(s.reconnects),
                  'refused': str(self.refused), 'last_refusal': self.last_refusal}
        if d.latest is not None:
            values['device_state'] = d.latest.state.name.lower()
            values['device_faults'] = str(d.latest.faults)
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status_to_msg(DiagStatus(level, 'couch_bridge',
                                                 f'link {d.state.value}: {d.reason}',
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
