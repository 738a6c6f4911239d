"""Bad setpoints never move the (ideal) couch: each is refused, reported, and joints hold."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState

from couch_interfaces import names, qos
from couch_interfaces.conversions import (
    JointSample,
    joint_state_from_msg,
    joint_state_to_msg,
    status_from_msg,
    time_from_ns,
)
from couch_interfaces.processes import NodeProcess

HEXAPOD = names.joint_names('hexapod')
GOOD = np.array([0.001, 0.002, 0.003, 0.004, 0.005, 0.006])


def _bad_setpoints(now_ns: int) -> dict[str, tuple[JointState, str]]:
    def fresh() -> JointState:
        return joint_state_to_msg(JointSample(names=HEXAPOD, position=GOOD * -3, stamp_ns=now_ns))

    nan = fresh()
    nan.position = [0.0, 0.0, math.nan, 0.0, 0.0, 0.0]
    unknown = fresh()
    unknown.name = [*HEXAPOD[:5], 'wheel']
    short = fresh()
    short.position = [0.0] * 5
    stale = fresh()
    stale.header.stamp = time_from_ns(now_ns - 5_000_000_000)
    zero = fresh()
    zero.header.stamp = time_from_ns(0)
    return {
        'nan': (nan, "position of joint 'base_leg_3' is nan"),
        'unknown joint': (unknown, "unknown ['wheel']"),
        'short array': (short, 'shape (5,) for 6 joint names'),
        'stale stamp': (stale, 's old'),
        'zero stamp': (zero, 'non-zero'),
    }


def test_bad_setpoints_are_refused_and_joints_hold(
    suite_process: Callable[..., NodeProcess],
    ros_node: object,
    spin_until: Callable[..., bool],
    arm_drives: Callable[..., object],
) -> None:
    """One plant, every kind of bad setpoint in turn: each refused with its reason, and the
    joints hold where the last good setpoint put them."""
    plant = suite_process('couch_sim', 'couch_ideal_plant')
    node = ros_node
    states: list[np.ndarray] = []
    reports: list[str] = []

    def on_state(msg: JointState) -> None:
        states.append(joint_state_from_msg(msg, expected_names=HEXAPOD, now_ns=None).position)

    def on_diag(msg: DiagnosticArray) -> None:
        reports.extend(status_from_msg(s).message for s in msg.status)

    node.create_subscription(JointState, names.TOPIC_JOINT_STATES, on_state, qos.STATE)
    node.create_subscription(DiagnosticArray, names.TOPIC_DIAGNOSTICS, on_diag, qos.STATE)
    pub = node.create_publisher(JointState, names.TOPIC_SETPOINT, qos.COMMAND)
    assert spin_until(node, lambda: states and pub.get_subscription_count() > 0, 30), plant.output()
    arm_drives(node, pub)  # a drive follows only the commands of who armed it

    now_ns = node.get_clock().now().nanoseconds
    pub.publish(joint_state_to_msg(JointSample(names=HEXAPOD, position=GOOD, stamp_ns=now_ns)))
    assert spin_until(node, lambda: np.array_equal(states[-1], GOOD), 10)

    for case in _bad_setpoints(node.get_clock().now().nanoseconds):
        # Stamped when it is sent: on a busy machine the cases before it can take longer
        # than the plant's 0.5 s age limit, and it would be refused as stale instead.
        bad, reason = _bad_setpoints(node.get_clock().now().nanoseconds)[case]
        pub.publish(bad)
        assert spin_until(node, lambda r=reason: any(r in x for x in reports), 10), \
            (case, reports, plant.output())
        count = len(states)
        assert spin_until(node, lambda c=count: len(states) > c + 20, 10), case
        for position in states[count - 1:]:
            np.testing.assert_array_equal(position, GOOD, err_msg=case)
    assert plant.output().count('setpoint refused, joints hold') >= 5, plant.output()


#: Per model: one joint beyond its limit (the reported case for the PPS: rotation 200°).
OUT_OF_LIMIT = {
    'pps': ('rotation', math.radians(200.0), 'rad'),
    'hexapod': ('base_leg_4', 0.30, 'm'),
    'tilt_roll': ('actuator_1', -0.08, 'm'),
}


@pytest.mark.parametrize('model', sorted(OUT_OF_LIMIT))
def test_setpoint_outside_the_joint_limits_is_refused_and_joints_hold(
    model: str,
    suite_process: Callable[..., NodeProcess],
    ros_node: object,
    spin_until: Callable[..., bool],
    arm_drives: Callable[..., object],
) -> None:
    joints = names.joint_names(model)
    good = np.full(len(joints), 0.001)
    plant = suite_process('couch_sim', 'couch_ideal_plant', '--ros-args', '-p', f'model:={model}')
    node = ros_node
    states: list[np.ndarray] = []
    reports: list[str] = []
    node.create_subscription(
        JointState, names.TOPIC_JOINT_STATES,
        lambda m: states.append(joint_state_from_msg(m, expected_names=joints, now_ns=None).position),
        qos.STATE)
    node.create_subscription(DiagnosticArray, names.TOPIC_DIAGNOSTICS, lambda m: reports.extend(
        status_from_msg(s).message for s in m.status), qos.STATE)
    pub = node.create_publisher(JointState, names.TOPIC_SETPOINT, qos.COMMAND)
    assert spin_until(node, lambda: states and pub.get_subscription_count() > 0, 60), plant.output()
    arm_drives(node, pub)

    pub.publish(joint_state_to_msg(JointSample(
        names=joints, position=good, stamp_ns=node.get_clock().now().nanoseconds)))
    assert spin_until(node, lambda: np.array_equal(states[-1], good), 10), plant.output()

    joint, value, unit = OUT_OF_LIMIT[model]
    bad = good.copy()
    bad[joints.index(joint)] = value
    # Every other joint moves too in this setpoint: it is refused whole, none of it applied.
    bad[[k for k in range(len(joints)) if joints[k] != joint]] = 0.002
    pub.publish(joint_state_to_msg(JointSample(
        names=joints, position=bad, stamp_ns=node.get_clock().now().nanoseconds)))
    reason = f'{joint} = {value:.9g} {unit} is outside its limit'
    assert spin_until(node, lambda: any(reason in r for r in reports), 10), (reports, plant.output())
    count = len(states)
    assert spin_until(node, lambda: len(states) > count + 20, 10)
    for position in states[count - 1:]:
        np.testing.assert_array_equal(position, good)
    assert plant.wait_for_line('setpoint refused, joints hold', timeout_s=5)
