#!/usr/bin/env python3
"""Plant benchmark: core step cost, offline chirp, batch plants, and the real-time node.

Prints one JSON object:
- ``core``: µs per 1 ms step of one hexapod plant following a moving reference;
- ``chirp``: real-time factor of the 200 s longitudinal chirp run offline;
- ``batch``: aggregate real-time factor of N plants stepped together (N = 100);
- ``node``: ``couch_plant`` as the room runs it (``room.yaml``'s ``thread_priority``:
  SCHED_FIFO 50 where allowed, sleeping between steps) publishing at 250 Hz for
  ``--node-seconds``, with this process subscribed to its joint states from another process:
  achieved step rate, wake-up lateness p50/p99/p99.9/max (from the node's /diagnostics), late
  steps (started more than 1 ms after their deadline, and caught up), how far simulated time
  is behind the clock at the end, delivered publish rate, the node's CPU, its real-time
  policy, the garbage collector's runs and longest pause since its start, its page faults,
  and the time the hypervisor took from this virtual machine's
  CPUs meanwhile (``steal`` in /proc/stat);
- ``node_loaded`` (with ``--load N``; ``bench/run_all`` gives 2): the same with N CPU-bound
  processes running beside it (``python -c 'while True: pass'``), as on a console PC that
  does other work.

``--thread-priority 0`` measures the node's own default (the default policy, with its active
wait before each step).

    .venv/bin/python bench/bench_plant.py [--node-seconds 60] [--skip-node] [--busy-wait-s S]
        [--thread-priority P] [--load N]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from couch_kinematics.poses import pose_from_correction
from couch_sim.plant.chirp import Chirp, run_chirp
from couch_sim.plant.core import Plant, default_parameters

ROOM = Path(__file__).resolve().parent.parent / 'couch_sim' / 'couch_sim' / 'room' / 'config' / 'room.yaml'
#: Issue 17's targets for the node: idle lateness p99 100 µs, p99.9 500 µs, CPU 40 % at 250 Hz
#: publishing; beside two CPU-bound processes p99 250 µs, late steps 0.1 %, no simulated
#: time lost: at the last report, simulated time within two steps of the clock (the step
#: in progress, and the moment between the two readings).
TARGETS = {'core_us_per_step': 50.0, 'chirp_real_time_factor': 20.0, 'batch_real_time_factor': 1000.0,
           'node_steps_per_s': 999.0, 'node_lateness_p99_us': 100.0, 'node_lateness_p999_us': 500.0,
           'node_cpu_percent': 40.0, 'node_loaded_lateness_p99_us': 250.0,
           'node_loaded_late_fraction': 0.001, 'node_loaded_sim_time_behind_ms': 2.0}
LOWER_IS_BETTER = {'core_us_per_step', 'node_lateness_p99_us', 'node_lateness_p999_us',
                   'node_cpu_percent', 'node_loaded_lateness_p99_us', 'node_loaded_late_fraction',
                   'node_loaded_sim_time_behind_ms'}


def room_priority() -> int:
    """The 1 kHz loops' SCHED_FIFO priority in the room's parameter file."""
    import yaml

    data = yaml.safe_load(ROOM.read_text())
    return int(data['couch_plant']['ros__parameters']['thread_priority'])


def steal_s() -> float:
    """CPU time the hypervisor took from this machine's CPUs so far (all CPUs), s."""
    fields = Path('/proc/stat').read_text().splitlines()[0].split()
    return int(fields[8]) / os.sysconf('SC_CLK_TCK')


def bench_core(steps: int = 20000) -> float:
    """µs per step of one hexapod plant following a 0.2 Hz reference."""
    plant = Plant(default_parameters())
    plant.run(10)  # compiled code warm
    poses = [pose_from_correction([0.0, 0.005 * np.sin(0.2 * 2 * np.pi * k * 1e-3), 0.0], [0, 0, 0])
             for k in range(steps)]
    started = time.perf_counter()
    for pose in poses:
        plant.set_pose_reference(pose)
        plant.step()
    return (time.perf_counter() - started) / steps * 1e6


def bench_batch(n: int = 100, steps: int = 5000) -> float:
    """Aggregate real-time factor of n plants: n × simulated time / wall time."""
    plant = Plant(default_parameters(), n=n)
    plant.set_pose_reference(np.stack([pose_from_correction([0.0, 0.0, 1e-4 * k], [0, 0, 0])
                                       for k in range(n)]))
    plant.run(10)
    started = time.perf_counter()
    plant.run(steps)
    return n * steps * plant.params.step_s / (time.perf_counter() - started)


def _stat(pid: int) -> list[str]:
    """The fields of /proc/PID/stat after the command name (field 3 on)."""
    return Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()


def _cpu_s(pid: int) -> float:
    fields = _stat(pid)
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def _page_faults(pid: int) -> tuple[int, int]:
    """The process's minor and major page faults so far."""
    fields = _stat(pid)
    return int(fields[7]), int(fields[9])


def _is_number(text: str) -> bool:
    """True for a diagnostics value that is a number (the figures, not the states)."""
    try:
        float(text)
    except ValueError:
        return False
    return True


@contextmanager
def cpu_load(processes: int) -> Iterator[None]:
    """``processes`` CPU-bound Python processes running until the block ends."""
    hogs = [subprocess.Popen([sys.executable, '-c', 'while True: pass']) for _ in range(processes)]
    try:
        yield
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()


def bench_node(seconds: float, busy_wait_s: float | None = None,
               thread_priority: int | None = None, load: int = 0) -> dict[str, object]:
    """Run couch_plant for ``seconds`` (its ``busy_wait_s`` and ``thread_priority``, None:
    its defaults) beside ``load`` CPU-bound processes and measure it from this process."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    from couch_interfaces import names, qos
    from couch_interfaces.conversions import status_from_msg
    from couch_interfaces.environment import suite_environment
    from couch_interfaces.processes import NodeProcess, find_executable

    env = suite_environment()
    env.setdefault('ROS_DOMAIN_ID', str(90 + os.getpid() % 10))
    os.environ['ROS_DOMAIN_ID'] = env['ROS_DOMAIN_ID']
    # The target is about a 250 Hz stream (the plant's default is 100 Hz).
    command = [find_executable('couch_sim', 'couch_plant'), '--ros-args',
               '-p', 'publish_rate_hz:=250.0']
    if busy_wait_s is not None:
        command += ['-p', f'busy_wait_s:={busy_wait_s!r}']
    if thread_priority is not None:
        command += ['-p', f'thread_priority:={thread_priority}']
    node_process = NodeProcess('plant', command, env=env, echo=None)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(env['ROS_DOMAIN_ID']))
    node = rclpy.create_node('bench_plant_probe', context=context)
    received = []
    stats: dict[str, float] = {}
    words: dict[str, str] = {}

    def on_state(_msg: JointState) -> None:
        received.append(time.monotonic())

    def on_diag(msg: DiagnosticArray) -> None:
        for status in msg.status:
            s = status_from_msg(status)
            if s.name == 'couch_plant':
                stats.update({k: float(v) for k, v in s.values.items() if _is_number(v)})
                words.update({k: v for k, v in s.values.items() if not _is_number(v)})

    node.create_subscription(JointState, names.TOPIC_JOINT_STATES, on_state, qos.STATE)
    node.create_subscription(DiagnosticArray, names.TOPIC_DIAGNOSTICS, on_diag, qos.STATE)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        with cpu_load(load):
            return _measure(executor, node_process.pid, received, stats, words, seconds, load)
    finally:
        executor.shutdown()
        node.destroy_node()
        context.try_shutdown()
        node_process.stop()


def _measure(executor: Any, pid: int, received: list[float], stats: dict[str, float],
             words: dict[str, str], seconds: float, load: int) -> dict[str, object]:
    """Spin ``executor`` for ``seconds`` once the first joint state came; the figures."""
    spin_once = executor.spin_once
    deadline = time.monotonic() + 30.0
    while not received and time.monotonic() < deadline:
        spin_once(timeout_sec=0.1)
    cpu0, wall0, count0, steal0 = _cpu_s(pid), time.monotonic(), len(received), steal_s()
    faults0 = _page_faults(pid)
    steps0, late0 = stats.get('steps', 0.0), stats.get('late_steps', 0.0)
    while time.monotonic() - wall0 < seconds:
        spin_once(timeout_sec=0.1)
    wall = time.monotonic() - wall0
    cpu, steal = _cpu_s(pid) - cpu0, steal_s() - steal0
    minor, major = (b - a for a, b in zip(faults0, _page_faults(pid)))
    delivered = (len(received) - count0) / wall
    for _ in range(15):  # the next diagnostics (1 Hz) for the lateness figures
        spin_once(timeout_sec=0.1)
    steps = stats.get('steps', 0.0) - steps0
    late = stats.get('late_steps', 0.0) - late0
    # The node's clock since its start (steps / rate) against its simulated time (steps ms).
    total, rate = stats.get('steps', 0.0), stats.get('step_rate_hz', 0.0)
    behind_ms = total / rate * 1e3 - total if rate > 0 else -1.0
    return {
        'seconds': wall,
        'load_processes': load,
        'realtime': words.get('realtime', 'not reported'),
        'steps_per_s': steps / wall if steps0 else stats.get('step_rate_hz', 0.0),
        'late_steps': late,
        'late_fraction': late / steps if steps > 0 else -1.0,
        'lateness_p50_us': stats.get('lateness_p50_us', -1.0),
        'lateness_p99_us': stats.get('lateness_p99_us', -1.0),
        'lateness_p999_us': stats.get('lateness_p999_us', -1.0),
        'lateness_max_us': stats.get('lateness_max_us', -1.0),
        'sim_time_behind_ms': behind_ms,
        'delivered_publish_hz': delivered,
        'cpu_percent': 100.0 * cpu / wall,
        'steal_percent': 100.0 * steal / wall,
        'collector': words.get('collector', 'not reported'),
        'collector_longest_us': stats.get('collector_longest_us', -1.0),
        'page_faults_minor': minor,
        'page_faults_major': major,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--node-seconds', type=float, default=60.0)
    parser.add_argument('--skip-node', action='store_true')
    parser.add_argument('--busy-wait-s', type=float, default=None,
                        help="the node's busy_wait_s (default: the node's default)")
    parser.add_argument('--thread-priority', type=int, default=None,
                        help="the node's thread_priority (default: the room's, room.yaml)")
    parser.add_argument('--load', type=int, default=0, metavar='N',
                        help='also measure the node beside N CPU-bound processes')
    parser.add_argument('--chirp-seconds', type=float, default=200.0)
    args = parser.parse_args()
    priority = room_priority() if args.thread_priority is None else args.thread_priority
    report: dict[str, Any] = {}
    report['core_us_per_step'] = bench_core()
    run = run_chirp(default_parameters(), 'longitudinal', Chirp(duration_s=args.chirp_seconds))
    report['chirp_real_time_factor'] = run.real_time_factor
    report['batch_real_time_factor'] = bench_batch()
    if not args.skip_node:
        node = bench_node(args.node_seconds, args.busy_wait_s, priority)
        report['node'] = node
        report['node_steps_per_s'] = node['steps_per_s']
        report['node_lateness_p99_us'] = node['lateness_p99_us']
        report['node_lateness_p999_us'] = node['lateness_p999_us']
        report['node_cpu_percent'] = node['cpu_percent']
        if args.load > 0:
            loaded = bench_node(args.node_seconds, args.busy_wait_s, priority, args.load)
            report['node_loaded'] = loaded
            report['node_loaded_lateness_p99_us'] = loaded['lateness_p99_us']
            report['node_loaded_late_fraction'] = loaded['late_fraction']
            report['node_loaded_sim_time_behind_ms'] = loaded['sim_time_behind_ms']
    report['targets'] = {
        key: {'target': target, 'measured': report[key],
              'met': (report[key] <= target) if key in LOWER_IS_BETTER else report[key] >= target}
        for key, target in TARGETS.items() if key in report
    }
    json.dump(report, sys.stdout, indent=2)
    print()


if __name__ == '__main__':
    main()
