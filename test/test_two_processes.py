"""Two processes of the suite exchange JointStates across processes on an isolated domain."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import JointState

from couch_interfaces import names, qos
from couch_interfaces.conversions import JointSample, joint_state_from_msg, joint_state_to_msg
from couch_interfaces.names import CouchModel
from couch_interfaces.processes import NodeProcess


def _client_args(*joints: str) -> list[str]:
    return ['--model', 'hexapod', *joints, '--wait', '--timeout-s', '15']


def test_setpoint_goes_out_and_joint_states_come_back(
    suite_process: Callable[..., NodeProcess],
) -> None:
    plant = suite_process('couch_sim', 'couch_ideal_plant')
    client = suite_process(
        'couch_controller', 'couch_send_setpoint',
        *_client_args('--joint-mm', 'base_leg_2=7.5', '--joint', 'base_leg_6=-0.002'),
    )
    assert client.wait(timeout_s=60) == 0, client.output()
    assert 'base_leg_2=0.0075' in client.output()
    assert 'base_leg_6=-0.002' in client.output()
    assert 'settled' in client.output()
    assert plant.returncode is None, plant.output()


def test_processes_on_another_domain_do_not_answer(
    suite_process: Callable[..., NodeProcess], domain_id: int
) -> None:
    other = dict(os.environ, ROS_DOMAIN_ID=str(domain_id % 100 + 1))
    suite_process('couch_sim', 'couch_ideal_plant', env=other)
    client = suite_process(
        'couch_controller', 'couch_send_setpoint',
        '--model', 'hexapod', '--joint-mm', 'base_leg_1=1', '--timeout-s', '2',
    )
    assert client.wait(timeout_s=60) == 1
    assert 'no /couch/joint_states within 2 s' in client.output()


def test_a_setpoint_the_couch_did_not_take_is_sent_again(
    suite_process: Callable[..., NodeProcess], ros_node: Any,
    spin_until: Callable[[object, Callable[[], bool], float], bool],
) -> None:
    """A couch that drops the first setpoint (as a plant still starting refuses a stale
    one) gets it again with a fresh stamp, and the client settles."""
    model = CouchModel.HEXAPOD
    joints = names.joint_names(model)
    position = np.zeros(len(joints))
    received: list[int] = []

    def on_setpoint(msg: JointState) -> None:
        sample = joint_state_from_msg(msg, expected_names=joints, now_ns=None)
        received.append(sample.stamp_ns)
        if len(received) >= 2:
            position[:] = sample.position

    def publish_state() -> None:
        ros_node.states.publish(joint_state_to_msg(JointSample(
            names=joints, position=position.copy(),
            stamp_ns=ros_node.get_clock().now().nanoseconds)))

    ros_node.states = ros_node.create_publisher(JointState, names.TOPIC_JOINT_STATES,
                                                qos.STATE_LATEST)
    ros_node.create_subscription(JointState, names.TOPIC_SETPOINT, on_setpoint, qos.COMMAND)
    ros_node.create_timer(0.02, publish_state)
    client = suite_process('couch_controller', 'couch_send_setpoint', '--model', 'hexapod',
                           '--joint-mm', 'base_leg_3=4', '--wait', '--timeout-s', '30',
                           '--resend-s', '0.5')
    assert spin_until(ros_node, lambda: client.returncode is not None, 60.0), client.output()
    assert client.returncode == 0, client.output()
    assert len(received) == 2, (received, client.output())
    assert received[1] > received[0]                      # a fresh stamp, not the old one
    assert 'sent again (1)' in client.output()
    assert 'settled' in client.output()
    assert position[joints.index('base_leg_3')] == pytest.approx(0.004)


@pytest.mark.parametrize('state', ['estop', 'stopped', 'fault'])
def test_a_setpoint_is_not_sent_again_once_a_drive_halted(
    suite_process: Callable[..., NodeProcess], ros_node: Any,
    spin_until: Callable[[object, Callable[[], bool], float], bool], state: str,
) -> None:
    """A couch that reports an e-stop (a stop, a fault) and is then reset must not move on a
    copy of a setpoint sent before: after the halt the client sends nothing more, and exits
    1 when the couch does not settle."""
    model = CouchModel.HEXAPOD
    joints = names.joint_names(model)
    position = np.zeros(len(joints))
    received: list[int] = []
    drive = {'state': state}

    def on_setpoint(msg: JointState) -> None:
        received.append(joint_state_from_msg(msg, expected_names=joints, now_ns=None).stamp_ns)
        # Reset 2 s after the refusal (the client has seen the halt by then, from 50 Hz
        # reports): a copy sent after that would move the couch.
        ros_node.create_timer(2.0, lambda: drive.update(state='running'))

    def publish() -> None:
        ros_node.states.publish(joint_state_to_msg(JointSample(
            names=joints, position=position.copy(),
            stamp_ns=ros_node.get_clock().now().nanoseconds)))
        ros_node.diagnostics.publish(DiagnosticArray(status=[DiagnosticStatus(
            name='couch_plant', level=DiagnosticStatus.OK, message=drive['state'],
            values=[KeyValue(key=names.DRIVE_STATE_KEY, value=drive['state'])])]))

    ros_node.states = ros_node.create_publisher(JointState, names.TOPIC_JOINT_STATES,
                                                qos.STATE_LATEST)
    ros_node.diagnostics = ros_node.create_publisher(DiagnosticArray, names.TOPIC_DIAGNOSTICS,
                                                     qos.STATE)
    ros_node.create_subscription(JointState, names.TOPIC_SETPOINT, on_setpoint, qos.COMMAND)
    ros_node.create_timer(0.02, publish)
    client = suite_process('couch_controller', 'couch_send_setpoint', '--model', 'hexapod',
                           '--joint-mm', 'base_leg_3=4', '--wait', '--timeout-s', '6',
                           '--resend-s', '1')
    assert spin_until(ros_node, lambda: client.returncode is not None, 60.0), client.output()
    assert client.returncode == 1, client.output()
    assert len(received) == 1, (received, client.output())
    assert f"reported drive state '{state}': the setpoint is not sent again" in client.output()
    assert 'sent again (' not in client.output()
