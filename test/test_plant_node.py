"""couch_plant across processes: closes the loop, refuses bad input, stops, publishes /clock."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from couch_interfaces import names, qos
from couch_interfaces.conversions import (
    StampedTransform,
    joint_state_from_msg,
    ns_from_time,
    pose_to_msg,
    status_from_msg,
)
from couch_interfaces.processes import NodeProcess
from couch_interfaces.realtime import may_use_fifo
from couch_kinematics.poses import pose_from_correction

HEXAPOD = names.joint_names('hexapod')


def test_setpoint_client_closes_the_loop_through_the_plant(
    suite_process: Callable[..., NodeProcess],
) -> None:
    plant = suite_process('couch_sim', 'couch_plant')
    client = suite_process(
        'couch_controller', 'couch_send_setpoint', '--model', 'hexapod',
        '--joint-mm', 'base_leg_1=3', '--joint-mm', 'base_leg_4=3',
        '--wait', '--tolerance-mm', '0.05', '--timeout-s', '20',
    )
    assert client.wait(timeout_s=90) == 0, client.output() + plant.output()
    assert 'settled' in client.output()


def test_bad_pose_is_refused_and_estop_holds(
    suite_process: Callable[..., NodeProcess], ros_node: object,
    spin_until: Callable[..., bool],
) -> None:
    plant = suite_process('couch_sim', 'couch_plant', '--ros-args', '-p', 'publish_clock:=true')
    node = ros_node
    states: list[np.ndarray] = []
    reports: list[str] = []
    clocks: list[int] = []
    node.create_subscription(
        JointState, names.TOPIC_JOINT_STATES,
        lambda m: states.append(joint_state_from_msg(m, expected_names=HEXAPOD, now_ns=None).position),
        qos.STATE)
    node.create_subscription(
        DiagnosticArray, names.TOPIC_DIAGNOSTICS,
        lambda m: reports.extend(status_from_msg(s).message for s in m.status), qos.STATE)
    node.create_subscription(Clock, names.TOPIC_CLOCK, lambda m: clocks.append(ns_from_time(m.clock)),
                             qos.STATE_BEST_EFFORT)
    pub = node.create_publisher(PoseStamped, names.TOPIC_REFERENCE_POSE, qos.COMMAND)
    estop = node.create_client(Trigger, names.SERVICE_DRIVE_ESTOP)
    assert spin_until(node, lambda: len(states) > 10 and pub.get_subscription_count() > 0
                      and estop.service_is_ready(), 60), plant.output()
    assert len(clocks) > 2 and all(b - a > 0 for a, b in zip(clocks, clocks[1:]))

    far = pose_from_correction([0.0, 0.4, 0.0], [0.0, 0.0, 0.0])  # beyond the sliders' stroke
    pub.publish(pose_to_msg(StampedTransform.from_matrix(far, node.get_clock().now().nanoseconds)))
    assert spin_until(node, lambda: any('pose reference refused' in r for r in reports), 10), reports
    count = len(states)
    assert spin_until(node, lambda: len(states) > count + 50, 10)
    assert np.abs(np.array(states[count:])).max() < 1e-6  # the couch held at home

    future = estop.call_async(Trigger.Request())
    assert spin_until(node, future.done, 10)
    assert future.result().success
    up = pose_from_correction([0.0, 0.0, 0.005], [0.0, 0.0, 0.0])
    pub.publish(pose_to_msg(StampedTransform.from_matrix(up, node.get_clock().now().nanoseconds)))
    assert spin_until(node, lambda: any('estopped' in r for r in reports), 10), reports
    count = len(states)
    assert spin_until(node, lambda: len(states) > count + 50, 10)
    assert np.abs(np.array(states[count:])).max() < 1e-6


def test_a_plant_that_sleeps_between_steps_keeps_time_and_says_so(
    suite_process: Callable[..., NodeProcess], ros_node: object,
    spin_until: Callable[..., bool],
) -> None:
    """busy_wait_s:=0 (the room's setting): steps still come at 1 kHz on average, late ones
    are caught up, and /diagnostics reports the setting in effect."""
    suite_process('couch_sim', 'couch_plant', '--ros-args', '-p', 'busy_wait_s:=0.0')
    reports: list[dict[str, str]] = []
    ros_node.create_subscription(
        DiagnosticArray, names.TOPIC_DIAGNOSTICS,
        lambda m: reports.extend(s.values for s in map(status_from_msg, m.status)
                                 if s.name == 'couch_plant'), qos.STATE)
    assert spin_until(ros_node, lambda: len(reports) >= 3, 30)
    last = reports[-1]
    assert float(last['busy_wait_s']) == 0.0
    assert last['timer_slack'] == 'tight'
    # Its stepping thread runs under SCHED_FIFO where this machine allows it (as root here).
    expected = 'SCHED_FIFO 50' if may_use_fifo() else 'SCHED_OTHER'
    assert last['realtime'].startswith(f'{expected}, memory not locked, CPUs '), last['realtime']
    # Simulated time is exact: one step per millisecond since the start, caught up.
    assert float(last['step_rate_hz']) == pytest.approx(1000.0, rel=0.01)
    assert float(last['sim_time_s']) == pytest.approx(int(last['steps']) * 1e-3)
