#!/usr/bin/env python3
"""Bag benchmarks: the 1 kHz recording soak and replay timing, across processes.

- ``soak``: ``couch_plant`` publishing joint states at 1 kHz and ``couch_record`` recording
  them for ``--soak-minutes`` (20 by default). The plant stamps each message with its
  simulated time, exactly 1 ms apart, so the recorded stamps show every loss: lost =
  (last − first) / 1 ms + 1 − recorded. Also the bag's size and files.
- ``replay``: a 200 s KIM liver trace converted with ``couch_trace_to_bag`` and played by
  ``couch_replay`` at rate 1; the node measures each message's publish lateness against its
  schedule (p50/p99/max), and this process the arrival jitter.
- ``split``: the recorder's cost of a split, in this process (no ROS): a
  ``SplitBagWriter`` with the room's nine topics and 0.9 s splits writes 60 s of a 100 Hz
  topic; the CPU time of each write that closed a split and opened the next, first and
  last (the bag's metadata grows with its files), and the CPU of the whole run as a share
  of a core.

Prints one JSON object.

    .venv/bin/python bench/bench_bags.py [--soak-minutes 20] [--skip-soak] [--skip-replay] [--skip-split]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
TRACE = ROOT / 'data' / 'traces' / 'kim' / 'LiverTraj_RegularBreathing70s_robot.txt'


def _env() -> dict[str, str]:
    from couch_interfaces.environment import suite_environment

    env = suite_environment()
    env.setdefault('ROS_DOMAIN_ID', str(70 + os.getpid() % 10))
    return env


def soak(minutes: float, work: Path) -> dict:
    from rosbags.highlevel import AnyReader

    from couch_interfaces.processes import NodeProcess, find_executable
    from couch_sim.bags.storage import jazzy_typestore

    env = _env()
    bag = work / 'soak'
    recorder = NodeProcess('recorder', [find_executable('couch_sim', 'couch_record'), '--ros-args',
                                        '-p', f'output:={bag}', '-p', "topics:=['/couch/joint_states']"],
                           env=env, echo=None)
    assert recorder.wait_for_line('recording to', 30), recorder.output()
    plant = NodeProcess('plant', [find_executable('couch_sim', 'couch_plant'), '--ros-args',
                                  '-p', 'publish_rate_hz:=1000.0'], env=env, echo=None)
    time.sleep(minutes * 60.0)
    plant.stop()
    time.sleep(2.0)
    recorder.stop()
    stamps = []
    with AnyReader([bag], default_typestore=jazzy_typestore()) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
    stamps = np.array(stamps)
    expected = int(round((stamps[-1] - stamps[0]) / 1e6)) + 1 if stamps.size else 0
    files = sorted(p for p in bag.iterdir() if p.suffix == '.mcap')
    return {
        'minutes': minutes,
        'recorded': int(stamps.size),
        'expected_from_stamps': expected,
        'lost': int(expected - stamps.size),
        'out_of_order': int(np.sum(np.diff(stamps) <= 0)),
        'files': len(files),
        'bag_mb': sum(p.stat().st_size for p in files) / 1e6,
    }


def replay(work: Path) -> dict:
    from couch_interfaces.processes import NodeProcess, find_executable
    from couch_sim.bags.trace_to_bag import main as trace_to_bag

    env = _env()
    bag = work / 'trace'
    trace_to_bag([str(TRACE), '--format', 'kim', str(bag)])
    player = NodeProcess('replay', [find_executable('couch_sim', 'couch_replay'), '--ros-args',
                                    '-p', f'bag:={bag}'], env=env, echo=None)
    code = player.wait(timeout_s=300)
    out = player.output()
    found = re.search(r'replay done: (\d+) messages.*p50 ([\d.]+) ms, p99 ([\d.]+) ms, max ([\d.]+) ms', out)
    if code != 0 or not found:
        raise RuntimeError(out)
    n, p50, p99, worst = found.groups()
    return {'messages': int(n), 'duration_s': 202.2, 'lateness_ms': {
        'p50': float(p50), 'p99': float(p99), 'max': float(worst)}, 'target_p99_ms': 2.0}


#: The room's recorded topics and their types (the split re-adds every topic).
ROOM_TOPICS = (
    ('/couch/joint_states', 'sensor_msgs/msg/JointState'),
    ('/couch/table_top_pose', 'geometry_msgs/msg/PoseStamped'),
    ('/couch/reference_pose', 'geometry_msgs/msg/PoseStamped'),
    ('/couch/setpoint', 'sensor_msgs/msg/JointState'),
    ('/couch/correction_request', 'geometry_msgs/msg/TransformStamped'),
    ('/couch/correction_status', 'diagnostic_msgs/msg/DiagnosticStatus'),
    ('/couch/tracking_error', 'geometry_msgs/msg/Vector3Stamped'),
    ('/patient/tumor_position', 'geometry_msgs/msg/PointStamped'),
    ('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray'),
)


def split(work: Path, seconds: float = 60.0, split_s: float = 0.9) -> dict:
    from couch_interfaces import qos
    from couch_sim.bags.record import offered_qos
    from couch_sim.bags.storage import SplitBagWriter

    per_split = []
    raw = bytes(200)
    started = time.process_time()
    with SplitBagWriter(work / 'split', 'mcap', split_duration_s=split_s) as writer:
        for topic, msgtype in ROOM_TOPICS:
            writer.add_topic(topic, msgtype, [offered_qos(qos.STATE)])
        for k in range(int(seconds * 100)):
            files, cpu = len(writer.stats.files), time.process_time()
            writer.write(ROOM_TOPICS[0][0], k * 10_000_000, raw)
            if len(writer.stats.files) > files:
                per_split.append(time.process_time() - cpu)
    cpu_s = time.process_time() - started
    return {'splits': len(per_split), 'first_split_cpu_ms': round(per_split[0] * 1e3, 1),
            'last_split_cpu_ms': round(per_split[-1] * 1e3, 1),
            'median_split_cpu_ms': round(float(np.median(per_split)) * 1e3, 1),
            'cpu_share_of_a_core': round(cpu_s / seconds, 3)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--soak-minutes', type=float, default=20.0)
    parser.add_argument('--skip-soak', action='store_true')
    parser.add_argument('--skip-replay', action='store_true')
    parser.add_argument('--skip-split', action='store_true')
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix='couch-bench-bags-'))
    report = {}
    try:
        if not args.skip_split:
            report['split'] = split(work)
        if not args.skip_replay:
            report['replay'] = replay(work)
        if not args.skip_soak:
            report['soak'] = soak(args.soak_minutes, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
