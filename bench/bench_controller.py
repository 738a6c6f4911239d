#!/usr/bin/env python3
"""Controller benchmark: correction request → first setpoint latency, across processes.

Starts ``couch_plant`` (PPS: its drives settle fast, so many requests fit in a minute) and
``couch_controller`` as their own processes, holds the enable from this process, and sends
``--requests`` small corrections one after another (each once the previous has settled, and
the enable released and pressed again: one correction per press). For
each it measures the time from publishing the request to receiving the first
``/couch/setpoint`` the controller publishes for it (both on this process's monotonic clock),
and prints JSON with p50/p99/max in ms.

    .venv/bin/python bench/bench_controller.py [--requests 100] [--model pps]

With ``--external-room`` it starts nothing: the plant and the controller run elsewhere (the
couch host of ``bench/bench_two_hosts.py``, this process on the console: the latency then
includes the request's way over the link and the setpoint's way back).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--requests', type=int, default=100)
    parser.add_argument('--model', default='pps')
    parser.add_argument('--after-press-s', type=float, default=0.0,
                        help='wait this long after each press before the request (0: at once, '
                             'racing the drive reset the press sends: such a request waits for '
                             'its answer, and starts at a control tick)')
    parser.add_argument('--thread-priority', type=int, default=0,
                        help='the controller\'s thread_priority (the room: 40; 0: default policy)')
    parser.add_argument('--external-room', action='store_true',
                        help='start no plant or controller: they run elsewhere (another host)')
    args = parser.parse_args()

    import rclpy
    from diagnostic_msgs.msg import DiagnosticStatus
    from geometry_msgs.msg import TransformStamped
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from std_srvs.srv import SetBool

    from couch_interfaces import names, qos
    from couch_interfaces.conversions import StampedTransform, status_from_msg, transform_to_msg
    from couch_interfaces.environment import suite_environment
    from couch_interfaces.processes import NodeProcess, find_executable
    from couch_kinematics.poses import pose_from_correction

    env = suite_environment()
    env.setdefault('ROS_DOMAIN_ID', str(80 + os.getpid() % 10))
    os.environ['ROS_DOMAIN_ID'] = env['ROS_DOMAIN_ID']
    ros_args = ['--ros-args', '-p', f'model:={args.model}']
    processes = [] if args.external_room else [
        NodeProcess('plant', [find_executable('couch_sim', 'couch_plant'), *ros_args], env=env,
                    echo=None),
        NodeProcess('controller', [find_executable('couch_controller', 'couch_controller'),
                                   *ros_args, '-p', f'thread_priority:={args.thread_priority}'],
                    env=env, echo=None),
    ]
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(env['ROS_DOMAIN_ID']))
    node = rclpy.create_node('bench_controller_probe', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    setpoints: list[float] = []
    statuses: list = []
    node.create_subscription(JointState, names.TOPIC_SETPOINT,
                             lambda _m: setpoints.append(time.monotonic()), qos.COMMAND)
    node.create_subscription(DiagnosticStatus, names.TOPIC_CORRECTION_STATUS,
                             lambda m: statuses.append(status_from_msg(m)), qos.LATCHED_STATUS)
    pub = node.create_publisher(TransformStamped, names.TOPIC_CORRECTION_REQUEST, qos.COMMAND)
    enable = node.create_client(SetBool, names.SERVICE_ENABLE)
    last_press = [0.0]

    def spin(condition, timeout_s: float) -> bool:  # noqa: ANN001
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() > deadline:
                return False
            if enable.service_is_ready() and time.monotonic() - last_press[0] > 0.15:
                enable.call_async(SetBool.Request(data=True))
                last_press[0] = time.monotonic()
            executor.spin_once(timeout_sec=0.005)
        return True

    def result(stamp: int) -> str | None:
        for s in statuses:
            if s.values.get('request_stamp_ns') == str(stamp) and \
                    s.values.get('result') in ('settled', 'not_settled', 'rejected', 'aborted'):
                return s.values['result']
        return None

    latencies, outcomes = [], []
    try:
        ready = spin(lambda: pub.get_subscription_count() > 0 and any(
            s.values.get('to') == 'idle' for s in statuses), 60)
        if not ready:
            raise RuntimeError('controller did not become ready:\n'
                               + (processes[1].output() if processes else ''))
        for k in range(args.requests):
            dz = 0.0005 if k % 2 == 0 else -0.0005
            stamp = node.get_clock().now().nanoseconds
            msg = transform_to_msg(StampedTransform.from_matrix(
                pose_from_correction([0.0, 0.0, dz], [0.0, 0.0, 0.0]), stamp))
            before = len(setpoints)
            sent = time.monotonic()
            pub.publish(msg)
            if spin(lambda before=before: len(setpoints) > before, 5.0):
                latencies.append(setpoints[before] - sent)
            spin(lambda stamp=stamp: result(stamp) is not None, 20.0)
            outcomes.append(result(stamp))
            # One correction per press of the enable: let go of it, and press it again.
            seen = len(statuses)
            enable.call_async(SetBool.Request(data=False))
            last_press[0] = time.monotonic()
            spin(lambda seen=seen: any(s.values.get('from') == 'disabled'
                                       and s.values.get('to') == 'idle'
                                       for s in statuses[seen:]), 5.0)
            spin(lambda: False, args.after_press_s)
    finally:
        node.destroy_node()
        context.try_shutdown()
        for p in processes:
            p.stop()
    lat_ms = np.array(latencies) * 1e3
    print(json.dumps({
        'model': args.model,
        'requests': args.requests,
        'after_press_s': args.after_press_s,
        'thread_priority': args.thread_priority,
        'outcomes': {o or 'no answer': outcomes.count(o) for o in set(outcomes)},
        'latency_ms': {'p50': float(np.percentile(lat_ms, 50)), 'p99': float(np.percentile(lat_ms, 99)),
                       'max': float(lat_ms.max()), 'count': int(lat_ms.size)},
    }, indent=2))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
