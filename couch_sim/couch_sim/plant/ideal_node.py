"""An ideal couch: its joints are wherever the last valid setpoint put them.

Like ros2_control's mock hardware, it mirrors commands to states, with no dynamics, so
that a controller can be tested without the full plant. A setpoint that breaks the
contract (unknown or missing joint, NaN, mismatched lengths, zero or stale stamp) or puts
any joint outside the model's joint limits (``couch_kinematics``, as ros2_control's joint
limits would) is refused whole, with the reason (joint, value, limit, unit) logged and
published on ``/diagnostics``; the joints hold.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState

from couch_interfaces import names, qos
from couch_interfaces.conversions import (
    JointSample,
    Level,
    Status,
    joint_state_from_msg,
    joint_state_to_msg,
    status_to_msg,
    time_from_ns,
)
from couch_interfaces.drive_arm import ROOM_KEY_PARAMETER, DriveGate, read_room_key
from couch_interfaces.errors import ContractError
from couch_interfaces.node_support import CouchNode, declare_parameters, run_node
from couch_interfaces.params import NodeHelp, ParameterSpec
from couch_kinematics.errors import KinematicsError
from couch_kinematics.models import load_model

PARAMETERS = (
    ParameterSpec('model', names.CouchModel.HEXAPOD.value, 'couch model',
                  choices=names.MODEL_NAMES),
    ParameterSpec('publish_rate_hz', 100.0, 'joint state publishing rate', unit='Hz',
                  exclusive_minimum=0.0, maximum=1000.0, read_only=False),
    ParameterSpec('max_setpoint_age_s', 0.5, 'oldest accepted setpoint stamp', unit='s',
                  exclusive_minimum=0.0, read_only=False, tightens='down'),
    ROOM_KEY_PARAMETER,
)

HELP = NodeHelp(
    'couch_ideal_plant',
    'An ideal couch, like ros2_control\'s mock hardware: /couch/joint_states mirror the last '
    'valid /couch/setpoint, with no dynamics. A setpoint that breaks the contract (unknown or '
    'missing joint, NaN, mismatched lengths, zero or stale stamp) or puts a joint outside '
    'the model\'s joint limits is refused whole, with the reason in the log and on '
    '/diagnostics, and the joints hold.',
    PARAMETERS,
    'couch_ideal_plant --ros-args -p model:=pps -p publish_rate_hz:=50.0',
)


class IdealPlantNode(CouchNode):
    """Publishes ``/couch/joint_states`` equal to the last accepted ``/couch/setpoint``."""

    def __init__(self) -> None:
        super().__init__('couch_ideal_plant')
        p = declare_parameters(self, PARAMETERS, on_change=self._on_parameters)
        self.model = names.CouchModel.parse(p['model'])
        self.publish_rate_hz = p['publish_rate_hz']
        self.max_setpoint_age_s = p['max_setpoint_age_s']
        key = read_room_key(p['room_key_file'])  # refused if others can read it

        self.joint_names = names.joint_names(self.model)
        self.kinematics = load_model(self.model.value)
        self.position = np.zeros(len(self.joint_names))
        self.accepted = 0
        self.rejected = 0
        self.last_rejection = ''

        self._state_pub = self.create_publisher(JointState, names.TOPIC_JOINT_STATES, qos.STATE)
        self._diag_pub = self.create_publisher(
            DiagnosticArray, names.TOPIC_DIAGNOSTICS, qos.STATE
        )
        self.create_subscription(JointState, names.TOPIC_SETPOINT, self._on_setpoint, qos.COMMAND)
        # Setpoints are followed only while the operator's controller arms this drive; an
        # ideal couch has no motion to brake when the arm ends: it holds where it is.
        self.gate = DriveGate(self, key, self._on_arm_lapse)
        self._state_timer = self.create_timer(1.0 / self.publish_rate_hz, self._publish_state)
        self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(
            f'ideal {self.model.value} couch, joints {list(self.joint_names)}, '
            f'publishing at {self.publish_rate_hz:g} Hz'
        )

    def _on_parameters(self, changed: dict[str, Any]) -> None:
        """A change at run time (checked by declare_parameters): rate and setpoint age (only
        lowered)."""
        if 'publish_rate_hz' in changed:
            self.publish_rate_hz = changed['publish_rate_hz']
            self._state_timer.timer_period_ns = int(1e9 / self.publish_rate_hz)
        if 'max_setpoint_age_s' in changed:
            self.max_setpoint_age_s = changed['max_setpoint_age_s']
        self.get_logger().info(', '.join(f'{k} now {v:g}' for k, v in changed.items()))

    def _on_setpoint(self, msg: JointState) -> None:
        try:
            sample = joint_state_from_msg(
                msg,
                expected_names=self.joint_names,
                now_ns=self.get_clock().now().nanoseconds,
                max_age_s=self.max_setpoint_age_s,
            )
            # The model's joint limits: refused whole, never clipped.
            self.kinematics.check_joints(sample.position)
            unarmed = self.gate.refusal(names.TOPIC_SETPOINT)
            if unarmed is not None:
                raise ContractError(unarmed)
        except (ContractError, KinematicsError) as err:
            self.rejected += 1
            self.last_rejection = str(err)
            self.get_logger().warning(f'setpoint refused, joints hold: {err}')
            self._publish_diagnostics()
            return
        self.accepted += 1
        self.position = sample.position.copy()

    def _on_arm_lapse(self, reason: str) -> None:
        self.get_logger().info(f'{reason} (an ideal couch holds where it is)')
        self._publish_diagnostics()

    def _publish_state(self) -> None:
        sample = JointSample(
            names=self.joint_names,
            position=self.position,
            velocity=np.zeros_like(self.position),
            stamp_ns=self.get_clock().now().nanoseconds,
        )
        self._state_pub.publish(joint_state_to_msg(sample))

    def _publish_diagnostics(self) -> None:
        level = Level.WARN if self.last_rejection else Level.OK
        status = Status(
            level=level,
            name=f'{self.get_name()}: setpoints',
            message=self.last_rejection or 'no setpoint refused',
            hardware_id=f'ideal_{self.model.value}',
            values={'accepted': str(self.accepted), 'rejected': str(self.rejected),
                    **self.gate.values()},
        )
        array = DiagnosticArray()
        array.header.stamp = time_from_ns(self.get_clock().now().nanoseconds)
        array.status = [status_to_msg(status)]
        self._diag_pub.publish(array)


def main(args: Sequence[str] | None = None) -> int:
    """Run the ideal plant node."""
    return run_node(IdealPlantNode, args, HELP)


if __name__ == '__main__':
    raise SystemExit(main())
