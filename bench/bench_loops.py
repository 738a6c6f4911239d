#!/usr/bin/env python3
"""The suite's other 1 kHz loops, idle and beside CPU-bound processes, and the machine's floor.

Each loop runs at the room's priority (``room.yaml``: SCHED_FIFO 50 where allowed) for
``--seconds``, once idle and once beside ``--load`` CPU-bound processes (as
``bench_plant.py --load``). Prints one JSON object:

- ``floor``: the suite's pacing (``couch_interfaces.pacing.Pacer``, 1 ms grid) in a bare
  Python process at that priority, with no ROS, no plant and no I/O: what this machine
  gives any such loop. The time the hypervisor took from this virtual machine's CPUs
  (``steal`` in /proc/stat) during the run is reported beside it;
- ``mock_device``: ``couch_mock_device`` (hexapod, 921 600 baud as in the room, status at
  100 Hz) behind its pty, with ``couch_bridge.driver.CouchDriver`` connected from this
  process; its plant loop's steps, late steps and wake-up lateness as its last line gives
  them;
- ``replay``: ``couch_replay`` playing a bag of 1 kHz joint states made for the run; its
  publish lateness and messages more than 1 ms late, from its last line.

A step is late when it starts more than one period after its deadline (the loop catches it
up at once: no simulated time is lost).

    .venv/bin/python bench/bench_loops.py [--seconds 20] [--load 2] [--only floor|mock_device|replay]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bench_plant import cpu_load, room_priority, steal_s

#: Targets of issue 17, for every 1 kHz loop: wake-up lateness p99 idle and loaded (µs),
#: late steps loaded (fraction).
TARGETS = {'lateness_p99_us': 100.0, 'loaded_lateness_p99_us': 250.0, 'loaded_late_fraction': 0.001}

_FLOOR = '''
import json, sys
from couch_interfaces.pacing import Pacer
from couch_interfaces.realtime import RealtimeRequest, make_thread_realtime
policy = make_thread_realtime(RealtimeRequest(priority=int(sys.argv[1])))
steps = int(float(sys.argv[2]) * 1000)
pacer = Pacer(1_000_000)
while pacer.steps < steps:
    pacer.wait()
print(json.dumps({'steps': pacer.steps, 'late_steps': pacer.late_steps,
                  'realtime': policy.describe(), **pacer.percentiles_us()}))
'''


def floor(seconds: float, priority: int) -> dict[str, Any]:
    out = subprocess.run([sys.executable, '-c', _FLOOR, str(priority), str(seconds)],
                         capture_output=True, text=True, timeout=seconds + 60, check=True)
    r = json.loads(out.stdout)
    return {'steps': r['steps'], 'late_steps': r['late_steps'], 'realtime': r['realtime'],
            'lateness_p50_us': r['p50'], 'lateness_p99_us': r['p99'],
            'lateness_p999_us': r['p999'], 'lateness_max_us': r['max']}


def _loop_figures(text: str) -> dict[str, Any]:
    """The figures of a mock device's ``loop N steps, L late, lateness p50 …`` report."""
    found = re.search(r'loop (\d+) steps, (\d+) late, lateness p50 (\d+) us, p99 (\d+) us, '
                      r'p99\.9 (\d+) us, max (\d+) us', text)
    if found is None:
        raise RuntimeError(text[-2000:])
    steps, late, p50, p99, p999, worst = (int(v) for v in found.groups())
    return {'steps': steps, 'late_steps': late, 'lateness_p50_us': p50, 'lateness_p99_us': p99,
            'lateness_p999_us': p999, 'lateness_max_us': worst}


def mock_device(seconds: float, priority: int) -> dict[str, Any]:
    from couch_bridge.driver import CouchDriver
    from couch_interfaces.environment import suite_environment
    from couch_interfaces.processes import NodeProcess, find_executable

    with tempfile.TemporaryDirectory(prefix='bench_loops_') as work:
        link = Path(work) / 'tty'
        device = NodeProcess('mock', [find_executable('couch_sim', 'couch_mock_device'),
                                      '--port-link', str(link), '--baud', '921600',
                                      '--thread-priority', str(priority)],
                             env=suite_environment(), echo=None)
        try:
            if not device.wait_for_line('couch on', 30):
                raise RuntimeError(device.output())
            driver = CouchDriver(str(link), 921600)
            driver.start()
            try:
                if not driver.wait_connected(10):
                    raise RuntimeError(driver.reason)
                time.sleep(seconds)
            finally:
                driver.close()
        finally:
            device.stop()
        out = device.output()
        figures = _loop_figures(out[out.rfind('stopped;'):])
        policy = re.search(r'baud, (.*)', out)
        figures['realtime'] = policy.group(1) if policy else 'not reported'
        return figures


def replay(seconds: float, priority: int) -> dict[str, Any]:
    import numpy as np

    from couch_interfaces.environment import suite_environment
    from couch_interfaces.processes import NodeProcess, find_executable
    from couch_sim.bags.storage import SplitBagWriter, jazzy_typestore

    store = jazzy_typestore()
    t = store.types
    joint_state = 'sensor_msgs/msg/JointState'
    with tempfile.TemporaryDirectory(prefix='bench_loops_') as work:
        bag = Path(work) / 'joints_1khz'
        start_ns = time.time_ns()
        with SplitBagWriter(bag, 'mcap', split_duration_s=3600.0) as writer:
            writer.add_topic('/couch/joint_states', joint_state)
            for k in range(int(seconds * 1000)):
                ns = start_ns + k * 1_000_000
                header = t['std_msgs/msg/Header'](
                    t['builtin_interfaces/msg/Time'](ns // 1_000_000_000, ns % 1_000_000_000), '')
                msg = t[joint_state](header, [f'leg_{i}' for i in range(1, 7)],
                                     *([np.arange(6) * 0.1] * 3))
                writer.write('/couch/joint_states', ns, store.serialize_cdr(msg, joint_state))
        env = suite_environment()
        env.setdefault('ROS_DOMAIN_ID', str(60 + os.getpid() % 10))
        player = NodeProcess('replay', [find_executable('couch_sim', 'couch_replay'), '--ros-args',
                                        '-p', f'bag:={bag}', '-p', f'thread_priority:={priority}'],
                             env=env, echo=None)
        code = player.wait(timeout_s=seconds + 120)
        out = player.output()
    found = re.search(r'replay done: (\d+) messages.*p50 ([\d.]+) ms, p99 ([\d.]+) ms, max ([\d.]+) ms; '
                      r'p99\.9 ([\d.]+) ms, (\d+) more than 1 ms late', out)
    if code != 0 or found is None:
        raise RuntimeError(out[-2000:])
    n, p50, p99, worst, p999, late = found.groups()
    collector = re.search(r'collector (.*)', out)
    return {'steps': int(n), 'late_steps': int(late), 'lateness_p50_us': float(p50) * 1e3,
            'lateness_p99_us': float(p99) * 1e3, 'lateness_p999_us': float(p999) * 1e3,
            'lateness_max_us': float(worst) * 1e3,
            'collector': collector.group(1).strip() if collector else 'not reported'}


def measured(run: Callable[[float, int], dict[str, Any]], seconds: float, priority: int,
             load: int) -> dict[str, Any]:
    """``run`` beside ``load`` CPU-bound processes, with the hypervisor's steal meanwhile."""
    with cpu_load(load):
        steal0, wall0 = steal_s(), time.monotonic()
        figures = run(seconds, priority)
        wall, steal = time.monotonic() - wall0, steal_s() - steal0
    figures['late_fraction'] = figures['late_steps'] / max(figures['steps'], 1)
    figures['load_processes'] = load
    figures['steal_percent'] = 100.0 * steal / wall
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--seconds', type=float, default=20.0)
    parser.add_argument('--load', type=int, default=2, metavar='N')
    parser.add_argument('--priority', type=int, default=None,
                        help="SCHED_FIFO priority (default: the room's, room.yaml)")
    parser.add_argument('--only', choices=('floor', 'mock_device', 'replay'), action='append')
    args = parser.parse_args()
    priority = room_priority() if args.priority is None else args.priority
    runs = {'floor': floor, 'mock_device': mock_device, 'replay': replay}
    report: dict[str, Any] = {'priority': priority, 'seconds': args.seconds}
    targets = {}
    for name in args.only or list(runs):
        idle = measured(runs[name], args.seconds, priority, 0)
        loaded = measured(runs[name], args.seconds, priority, args.load)
        report[name] = {'idle': idle, 'loaded': loaded}
        for key, target, value in (('lateness_p99_us', TARGETS['lateness_p99_us'], idle['lateness_p99_us']),
                                   ('loaded_lateness_p99_us', TARGETS['loaded_lateness_p99_us'],
                                    loaded['lateness_p99_us']),
                                   ('loaded_late_fraction', TARGETS['loaded_late_fraction'],
                                    loaded['late_fraction'])):
            targets[f'{name}_{key}'] = {'target': target, 'measured': value, 'met': value <= target}
    report['targets'] = targets
    json.dump(report, sys.stdout, indent=2)
    print()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
