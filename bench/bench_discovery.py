#!/usr/bin/env python3
"""How long a participant that joins a running system waits to be matched.

A long-lived listener (as a running room is) and, one after the other, ``--joins`` short-lived
processes that each create a publisher and publish at 100 Hz; the figure is the time from the
joiner's publisher existing to the listener's first message from it (discovery only: the
joiner's start-up is not counted). Measured twice, each in a process of its own (Fast DDS
reads its profile once per process): with Fast DDS's defaults (participants announce
themselves every 3 s) and with the suite's profile (``couch_interfaces/fastdds_profile.xml``,
every 0.5 s). Prints one JSON object: per variant the joins, p50, p95 and maximum of the wait
(of the joins that matched), how many waited more than 1 s and how many did not match in 20 s.

    .venv/bin/python bench/bench_discovery.py [--joins 30]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

#: The joiner: a publisher at 100 Hz that says when it exists (wall clock, as the listener's).
JOINER = (
    'import time, rclpy\n'
    'from std_msgs.msg import Empty\n'
    'rclpy.init()\n'
    'node = rclpy.create_node("couch_bench_joiner")\n'
    'pub = node.create_publisher(Empty, "/couch_bench/join", 10)\n'
    'print("ready", time.time(), flush=True)\n'
    'node.create_timer(0.01, lambda: pub.publish(Empty()))\n'
    'rclpy.spin(node)\n'
)
VARIANTS = ('fast_dds_defaults', 'suite_profile')


def measure(joins: int) -> dict:
    """In this process (its environment chose the profile): the joins' waits."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Empty

    rclpy.init()
    node = rclpy.create_node('couch_bench_listener')
    received: list[float] = []
    node.create_subscription(Empty, '/couch_bench/join', lambda _: received.append(time.time()),
                             10)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    waits_s: list[float] = []
    never = 0  # joins not matched within 20 s
    for _ in range(joins):
        received.clear()
        joiner = subprocess.Popen([sys.executable, '-c', JOINER], stdout=subprocess.PIPE,
                                  text=True)
        assert joiner.stdout is not None
        line = joiner.stdout.readline().split()
        if line[:1] != ['ready']:
            joiner.kill()
            joiner.wait()
            raise SystemExit(f'a joiner ended before its publisher existed: {line}')
        ready = float(line[1])
        deadline = time.monotonic() + 20.0
        while not received and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.005)
        joiner.terminate()
        try:
            joiner.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            joiner.kill()
            joiner.wait()
        if received:
            waits_s.append(received[0] - ready)
        else:
            never += 1
        # Let the listener see the joiner go before the next one comes.
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
    node.destroy_node()
    rclpy.shutdown()
    waits = np.array(waits_s)
    matched = waits.size > 0  # the wait's figures are of the joins that matched
    return {
        'joins': joins,
        'never_matched': never,
        'wait_p50_s': round(float(np.percentile(waits, 50)), 3) if matched else None,
        'wait_p95_s': round(float(np.percentile(waits, 95)), 3) if matched else None,
        'wait_max_s': round(float(waits.max()), 3) if matched else None,
        'waits_over_1_s': int((waits > 1.0).sum()),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--joins', type=int, default=30)
    parser.add_argument('--variant', choices=VARIANTS, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.variant:
        print(json.dumps(measure(args.joins)))
        return 0

    from couch_interfaces.domains import claim_domain_id
    from couch_interfaces.environment import FASTDDS_PROFILE, suite_environment

    claim = claim_domain_id()
    report: dict = {'domain_id': claim.domain_id}
    for variant in VARIANTS:
        env = suite_environment(dict(os.environ, ROS_DOMAIN_ID=str(claim.domain_id)))
        env.pop('FASTDDS_DEFAULT_PROFILES_FILE', None)
        if variant == 'suite_profile':
            env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(FASTDDS_PROFILE)
        else:
            env.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)
        done = subprocess.run([sys.executable, __file__, '--variant', variant, '--joins',
                               str(args.joins)], env=env, capture_output=True, text=True,
                              check=False)
        if done.returncode != 0:
            print(done.stderr[-3000:], file=sys.stderr)
            return 1
        report[variant] = json.loads(done.stdout.strip().splitlines()[-1])
    print(json.dumps(report, indent=2))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
