"""couch_plant across processes: closes the loop, refuses bad input, stops, publishes /clock."""

from __future__ import annotations

import os
import re
import time
from collections.abc import Callable
from pathlib import Path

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
from couch_sim.plant.node import BUSY_WAIT_S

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
    """Under SCHED_FIFO (the room's thread_priority) the plant sleeps between its steps
    whatever busy_wait_s says (here its default): steps still come at 1 kHz on average, late
    ones are caught up, and /diagnostics reports the setting in effect."""
    plant = suite_process('couch_sim', 'couch_plant', '--ros-args', '-p', 'thread_priority:=50')
    reports: list[dict[str, str]] = []
    ros_node.create_subscription(
        DiagnosticArray, names.TOPIC_DIAGNOSTICS,
        lambda m: reports.extend(s.values for s in map(status_from_msg, m.status)
                                 if s.name == 'couch_plant'), qos.STATE)
    assert spin_until(ros_node, lambda: len(reports) >= 3, 30)
    last = reports[-1]
    # Where SCHED_FIFO is refused, the default policy's active wait stays.
    assert float(last['busy_wait_s']) == pytest.approx(0.0 if may_use_fifo() else BUSY_WAIT_S)
    assert last['timer_slack'] == 'tight'
    # Its stepping thread runs under SCHED_FIFO 50 as asked, where this machine allows it.
    expected = 'SCHED_FIFO 50' if may_use_fifo() else 'SCHED_OTHER'
    assert last['realtime'].startswith(f'{expected}, memory not locked, CPUs '), last['realtime']
    # Every thread of the process, not the stepping thread alone: they share the interpreter
    # lock, and one under the default policy would hold the stepping thread up.
    policies = {int(stat.read_text().rsplit(')', 1)[1].split()[38])
                for stat in Path(f'/proc/{plant.pid}/task').glob('*/stat')}
    assert policies == ({os.SCHED_FIFO} if may_use_fifo() else {os.SCHED_OTHER}), policies
    # Simulated time is exact: one step per millisecond since the start, caught up.
    assert float(last['step_rate_hz']) == pytest.approx(1000.0, rel=0.01)
    assert float(last['sim_time_s']) == pytest.approx(int(last['steps']) * 1e-3)
    # The collector's runs since the start, and its longest pause.
    assert re.fullmatch(r'gen0 \d+.*, gen1 \d+.*, gen2 \d+.*', last['collector']), last['collector']
    assert float(last['collector_longest_us']) >= 0.0


def test_a_flood_of_bad_setpoints_is_counted_and_summed_up_not_logged_line_by_line(
    suite_process: Callable[..., NodeProcess], ros_node: object,
    spin_until: Callable[..., bool],
) -> None:
    """Setpoints with a NaN, as fast as this process sends them (500, or until the plant has
    taken 50: the command QoS keeps the newest few when the plant falls behind): every one
    it takes is counted on
    /diagnostics, the log says the first at once and then how many per second, and the
    couch holds."""
    plant = suite_process('couch_sim', 'couch_plant', '--ros-args', '-p', 'busy_wait_s:=0.0')
    reports: list[dict[str, str]] = []
    states: list[np.ndarray] = []
    ros_node.create_subscription(
        DiagnosticArray, names.TOPIC_DIAGNOSTICS,
        lambda m: reports.extend(s.values for s in map(status_from_msg, m.status)
                                 if s.name == 'couch_plant'), qos.STATE)
    ros_node.create_subscription(
        JointState, names.TOPIC_JOINT_STATES,
        lambda m: states.append(joint_state_from_msg(m, expected_names=HEXAPOD,
                                                     now_ns=None).position), qos.STATE)
    pub = ros_node.create_publisher(JointState, names.TOPIC_SETPOINT, qos.COMMAND)
    assert spin_until(ros_node, lambda: len(states) > 10 and pub.get_subscription_count() > 0,
                      60), plant.output()
    start = len(states)

    def refused_so_far() -> int:
        return int(reports[-1]['refused_commands']) if reports else 0

    # A flood until the plant has taken 50 (how many of 500 it takes depends on its share of
    # the machine: beside two CPU-bound processes it once took 41), 30 s at most.
    flood_start = time.monotonic()
    deadline = flood_start + 30.0
    k = 0
    while (k < 500 or refused_so_far() < 50) and time.monotonic() < deadline:
        msg = JointState(name=list(HEXAPOD), position=[float('nan')] + [0.0] * 5)
        msg.header.stamp = ros_node.get_clock().now().to_msg()
        pub.publish(msg)
        if k % 10 == 0:
            spin_until(ros_node, lambda: False, 0.002)
        k += 1
    flood_s = time.monotonic() - flood_start

    def summed() -> int:
        lines = [x for x in plant.lines if 'setpoint refused' in x]
        return sum(int(m.group(1)) if (m := re.search(r'\((\d+) refused since', x)) else 1
                   for x in lines)

    # Once the flood is over, the log has summed up every refusal the diagnostics count.
    assert spin_until(ros_node, lambda: len(reports) > 2 and reports[-1]['refused_commands']
                      == reports[-2]['refused_commands'] == str(summed()), 20), \
        (reports[-1:], plant.output())
    refused = int(reports[-1]['refused_commands'])
    # Real-time scheduling is off unless asked for (the room asks).
    assert reports[-1]['realtime'].startswith('SCHED_OTHER, '), reports[-1]['realtime']
    lines = [x for x in plant.lines if 'setpoint refused' in x]
    # The first at once, then at most one summary a second (of the flood, and one after).
    assert refused >= 50 and 2 <= len(lines) <= 12 + int(flood_s), (refused, flood_s, lines)
    assert np.abs(np.array(states[start:]) - states[start]).max() < 1e-6
