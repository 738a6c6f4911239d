"""couch_record when its writes fail, as processes: a real full disk (a small tmpfs) and its
bag folder removed while it records, at 1 kHz.

It must never lose data silently: the failed write is an ERROR line with the path and the
reason, /diagnostics goes to ERROR with the counts, the process exits with status 3 after a
last line (received = recorded + lost), and what the bag holds is exactly what its
metadata counts, readable by rosbags and by the mcap reader. Ahead of the full disk it warns
with its estimate of the minutes left.
"""

from __future__ import annotations

import re
import shutil
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from rosbags.highlevel import AnyReader
from sensor_msgs.msg import JointState

from couch_interfaces import names, qos
from couch_interfaces.conversions import JointSample, joint_state_to_msg, status_from_msg
from couch_interfaces.processes import NodeProcess
from couch_sim.bags.record_watch import EXIT_WRITE_FAILED
from couch_sim.bags.storage import jazzy_typestore
from couch_sim.bags.storage import mcap_message_count as mcap_count

HEXAPOD = names.joint_names('hexapod')
RATE_HZ = 1000.0
SPLIT_S = 0.9  # the room's
FINAL = re.compile(r'couch_record: recording failed: (?P<why>.*); (?P<received>\d+) messages '
                   r'received, (?P<recorded>\d+) recorded in (?P<bag>.*), (?P<lost>\d+) lost$')
#: A test's recorder ends within this long of the failure (1 s of ERROR reports, then exit).
END_S = 15.0


def leave_free(mount: Path, free_bytes: int) -> None:
    """Fill ``mount`` until ``free_bytes`` are left."""
    size = shutil.disk_usage(mount).free - free_bytes
    with (mount / 'filler').open('wb') as f:
        f.write(b'\0' * max(size, 0))


class JointStream:
    """Joint states at RATE_HZ from a thread of the test; position[0] is the number of each."""

    def __init__(self, node: object) -> None:
        self.publisher = node.create_publisher(JointState, names.TOPIC_JOINT_STATES, qos.STATE)
        self.clock = node.get_clock()
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        period_s = 1.0 / RATE_HZ
        due = time.monotonic()
        while not self._stop.is_set():
            q = np.full(6, float(self.sent))
            self.publisher.publish(joint_state_to_msg(JointSample(
                HEXAPOD, q, stamp_ns=self.clock.now().nanoseconds)))
            self.sent += 1
            due += period_s
            pause = due - time.monotonic()
            if pause > 0:
                time.sleep(pause)
            elif pause < -0.1:
                due = time.monotonic()  # fell behind (a loaded machine): no burst

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


class Reports:
    """couch_record's /diagnostics statuses, with their arrival times."""

    def __init__(self, node: object) -> None:
        self.statuses: list[tuple[float, object]] = []
        node.create_subscription(DiagnosticArray, names.TOPIC_DIAGNOSTICS, self._on, qos.STATE)

    def _on(self, msg: DiagnosticArray) -> None:
        for raw in msg.status:
            status = status_from_msg(raw)
            if status.name == 'couch_record':
                self.statuses.append((time.monotonic(), status))

    def at(self, level: int) -> list[object]:
        return [s for _, s in self.statuses if int(s.level) == level]


def line_time(process: NodeProcess, text: str, timeout_s: float) -> list[float]:
    """A thread that notes the wall time (s) at which an output line with ``text`` came."""
    seen: list[float] = []

    def watch() -> None:
        if process.wait_for_line(text, timeout_s):
            seen.append(time.time())
    threading.Thread(target=watch, daemon=True).start()
    return seen


def record_until_it_stops(suite_process: Callable[..., NodeProcess], ros_node: object,
                          spin_until: Callable[..., bool], bag: Path,
                          during: Callable[[NodeProcess, JointStream], None] = lambda p, s: None,
                          storage: str = 'mcap'
                          ) -> tuple[NodeProcess, Reports, JointStream, list[float], float]:
    recorder = suite_process('couch_sim', 'couch_record', '--ros-args', '-p', f'output:={bag}',
                             '-p', 'discovery_period_s:=0.2', '-p', f'split_duration_s:={SPLIT_S}',
                             '-p', f'storage:={storage}')
    assert recorder.wait_for_line('recording to', timeout_s=30), recorder.output()
    reports = Reports(ros_node)
    stream = JointStream(ros_node)
    assert spin_until(ros_node, lambda: stream.publisher.get_subscription_count() > 0, 30), \
        recorder.output()
    failed_at = line_time(recorder, 'recording stopped: write failed:', 60)
    started = time.monotonic()
    stream.start()
    try:
        during(recorder, stream)
        assert spin_until(ros_node, lambda: recorder.returncode is not None, 30), \
            recorder.output()[-3000:]
    finally:
        stream.stop()
    spin_until(ros_node, lambda: False, 0.2)  # the last reports in flight
    return recorder, reports, stream, failed_at, time.monotonic() - started


def final_counts(recorder: NodeProcess) -> dict[str, str]:
    lines = [m.groupdict() for m in map(FINAL.search, recorder.output().splitlines()) if m]
    assert len(lines) == 1, recorder.output()[-3000:]
    return lines[0]


def read_bag(bag: Path) -> tuple[dict, dict[str, list]]:
    info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    out: dict[str, list] = {}
    with AnyReader([bag], default_typestore=jazzy_typestore()) as reader:
        for conn, _, raw in reader.messages():
            out.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
    return info, out


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_a_full_disk_stops_the_recorder_with_an_error_and_a_readable_bag(
        small_tmpfs: Path, suite_process: Callable[..., NodeProcess], ros_node: object,
        spin_until: Callable[..., bool], storage: str) -> None:
    # 1.5 MB left: at 1 kHz (about 0.3 MB/s of bag) some five seconds, well under the
    # warning's 5 minutes from the first estimate on.
    leave_free(small_tmpfs, 1_500_000)
    bag = small_tmpfs / 'bag'
    recorder, reports, stream, failed_at, took_s = record_until_it_stops(
        suite_process, ros_node, spin_until, bag, storage=storage)
    out = recorder.output()
    assert recorder.wait(timeout_s=10) == EXIT_WRITE_FAILED, out[-3000:]
    # The error: the path (on the tmpfs) and the reason.
    error = next(line for line in out.splitlines() if 'recording stopped: write failed:' in line)
    assert '[ERROR]' in error and str(small_tmpfs) in error, error
    # The OS's words, or SQLite's for the same (it reports a full disk as its own error).
    assert ('No space left on device (ENOSPC)' in error
            or 'OperationalError: database or disk is full' in error), error
    # The warning came first, with the estimate.
    warned = [s for s in reports.at(1) if 'disk nearly full' in s.message]
    assert warned, [s.message for _, s in reports.statuses][:5]
    assert re.search(r'MB free, [0-9.]+ min left at [0-9.]+ kB/s', warned[0].message), warned[0]
    assert 'disk nearly full' in out.split('write failed')[0]
    # The counts, consistent in the last line and on /diagnostics.
    final = final_counts(recorder)
    received, recorded, lost = (int(final[k]) for k in ('received', 'recorded', 'lost'))
    assert received == recorded + lost and lost > 0 and recorded > 0, final
    errors = reports.at(2)
    assert errors, [s.message for _, s in reports.statuses][-5:]
    assert (errors[-1].values['received'], errors[-1].values['recorded'],
            errors[-1].values['lost_write']) == (str(received), str(recorded), str(lost))
    assert error.split('write failed: ')[1] in errors[-1].message
    # The bag holds exactly what its metadata counts, readable by rosbags and mcap.
    info, back = read_bag(bag)
    assert info['storage_identifier'] == storage
    assert all(f.endswith('.mcap' if storage == 'mcap' else '.db3')
               for f in info['relative_file_paths'])
    assert info['message_count'] == recorded == sum(len(v) for v in back.values())
    assert {t['topic_metadata']['name']: t['message_count']
            for t in info['topics_with_message_count'] if t['message_count']} == \
        {topic: len(msgs) for topic, msgs in back.items()}
    if storage == 'mcap':
        assert mcap_count(bag) == recorded
    assert sorted(p.name for p in bag.iterdir()) == sorted(['metadata.yaml',
                                                            *info['relative_file_paths']])
    assert not list(small_tmpfs.glob('.bag.recording-*'))
    numbers = [m.position[0] for m in back[names.TOPIC_JOINT_STATES]]
    assert numbers == sorted(numbers) and len(numbers) > 1000
    # The error came within a split of the last message that fit on the disk (the split
    # being written is in memory until it closes), plus a margin for a loaded machine.
    end_s = (info['starting_time']['nanoseconds_since_epoch'] + info['duration']['nanoseconds']) / 1e9
    assert failed_at, out[-2000:]
    latency_s = failed_at[0] - end_s
    print(f'\nfull disk ({storage}): sent {stream.sent}, received {received}, recorded {recorded}, lost '
          f'{lost}; error line {latency_s:.3f} s after the last message that fit '
          f'(split {SPLIT_S} s); {took_s:.1f} s of recording; {len(info["files"])} files')
    assert 0.0 < latency_s < SPLIT_S + 1.5, latency_s


def test_a_removed_bag_folder_stops_the_recorder_and_loses_what_it_held(
        tmp_path: Path, suite_process: Callable[..., NodeProcess], ros_node: object,
        spin_until: Callable[..., bool]) -> None:
    bag = tmp_path / 'bag'
    removed_at: list[float] = []

    def remove(recorder: NodeProcess, stream: JointStream) -> None:
        assert spin_until(ros_node, lambda: len(list(bag.glob('*.mcap'))) >= 2, 20), \
            recorder.output()[-2000:]
        shutil.rmtree(bag)
        removed_at.append(time.time())

    recorder, reports, stream, failed_at, _ = record_until_it_stops(
        suite_process, ros_node, spin_until, bag, remove)
    out = recorder.output()
    assert recorder.wait(timeout_s=10) == EXIT_WRITE_FAILED, out[-3000:]
    error = next(line for line in out.splitlines() if 'recording stopped: write failed:' in line)
    # Whichever write comes first after the removal fails: a split's file or the metadata
    # the recorder rewrites at each split.
    failed_path = error.split('write failed: ')[1].split(':')[0]
    assert (failed_path.startswith(f'{bag}/bag_') or failed_path == f'{bag}/metadata.yaml') \
        and 'No such file or directory (ENOENT)' in error, error
    assert re.search(r'the bag folder .* is gone: its \d+ file\(s\), \d+ messages, are lost',
                     out), out[-2000:]
    final = final_counts(recorder)
    received, recorded, lost = (int(final[k]) for k in ('received', 'recorded', 'lost'))
    assert recorded == 0 and lost == received > 1000, final
    errors = reports.at(2)
    assert errors and errors[-1].values['lost_write'] == str(lost), reports.statuses[-3:]
    assert not bag.exists()  # not made again: a bag missing its start would mislead
    assert not list(tmp_path.glob('.bag.recording-*'))
    latency_s = failed_at[0] - removed_at[0]
    print(f'\nremoved folder: received {received}, lost {lost}; error line {latency_s:.3f} s '
          'after the removal')
    assert 0.0 < latency_s < SPLIT_S + 1.5, latency_s
