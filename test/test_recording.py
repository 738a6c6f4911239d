"""couch_record and couch_replay across processes: round trip, SIGKILL, rosbag2's own bags."""

from __future__ import annotations

import re
import signal
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped, PoseStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.highlevel import AnyReader
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from couch_interfaces import names, qos
from couch_interfaces.conversions import (
    JointSample,
    StampedTransform,
    StampedVector,
    joint_state_to_msg,
    point_to_msg,
    pose_to_msg,
)
from couch_interfaces.processes import NodeProcess
from couch_kinematics.poses import pose_from_correction
from couch_sim.bags.storage import jazzy_typestore

FIXTURES = Path(__file__).resolve().parents[1] / 'data' / 'rosbag2_fixtures'
HEXAPOD = names.joint_names('hexapod')


def read_back(bag: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with AnyReader([bag], default_typestore=jazzy_typestore()) as reader:
        for conn, _, raw in reader.messages():
            out.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
    return out


def mcap_count(bag: Path) -> int:
    import mcap.reader
    from mcap_ros2.decoder import DecoderFactory

    count = 0
    for f in sorted(bag.glob('*.mcap')):
        with f.open('rb') as fh:
            count += sum(1 for _ in mcap.reader.make_reader(
                fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    return count


def test_record_live_topics_and_read_every_message_back(
        suite_process: Callable[..., NodeProcess], ros_node: object,
        spin_until: Callable[..., bool], tmp_path: Path) -> None:
    bag = tmp_path / 'room'
    recorder = suite_process('couch_sim', 'couch_record', '--ros-args', '-p', f'output:={bag}',
                             '-p', 'discovery_period_s:=0.2')
    assert recorder.wait_for_line('recording to', timeout_s=30), recorder.output()
    node = ros_node
    from diagnostic_msgs.msg import DiagnosticArray

    from couch_interfaces.conversions import status_from_msg
    reports: list = []
    node.create_subscription(DiagnosticArray, names.TOPIC_DIAGNOSTICS, lambda m: reports.extend(
        status_from_msg(x) for x in m.status if x.name == 'couch_record'), qos.STATE)
    # Publishers that appear after the recorder started.
    joints = node.create_publisher(JointState, names.TOPIC_JOINT_STATES, qos.STATE)
    pose = node.create_publisher(PoseStamped, names.TOPIC_TABLE_TOP_POSE, qos.STATE)
    tumour = node.create_publisher(PointStamped, names.TOPIC_TUMOR_POSITION, qos.STATE)
    status = node.create_publisher(DiagnosticStatus, names.TOPIC_CORRECTION_STATUS,
                                   qos.LATCHED_STATUS)
    assert spin_until(node, lambda: all(p.get_subscription_count() > 0
                                        for p in (joints, pose, tumour, status)), 30), \
        recorder.output()
    sent_joints, sent_points = [], []
    for k in range(200):
        stamp = node.get_clock().now().nanoseconds
        q = np.linspace(0.001, 0.006, 6) * (k + 1)
        joints.publish(joint_state_to_msg(JointSample(HEXAPOD, q, q * 2, q * 3, stamp)))
        sent_joints.append(q)
        p = np.array([1e-4 * k, -2e-4 * k, 3e-4 * k])
        tumour.publish(point_to_msg(StampedVector(p, stamp)))
        sent_points.append(p)
        if k % 20 == 0:
            pose.publish(pose_to_msg(StampedTransform.from_matrix(
                pose_from_correction([0.001 * k, 0, 0], [0, 0, 0.001 * k]), stamp)))
        if k == 100:
            status.publish(DiagnosticStatus(level=b'\x00', name='couch_controller/correction',
                                            message='settled', hardware_id='hexapod',
                                            values=[KeyValue(key='result', value='settled')]))
        time.sleep(0.005)
    assert spin_until(node, lambda: any(
        r.values.get(f'count{names.TOPIC_JOINT_STATES}') == '200' for r in reports), 10)
    last = reports[-1].values
    assert last['lost'] == '0' and int(last['bytes_on_disk']) > 10_000 and int(last['files']) >= 1
    assert recorder.stop() == 0, recorder.output()
    back = read_back(bag)
    got_joints = back[names.TOPIC_JOINT_STATES]
    assert len(got_joints) == 200
    assert all(np.allclose(m.position, q) and np.allclose(m.effort, 3 * q)
               and list(m.name) == list(HEXAPOD) for m, q in zip(got_joints, sent_joints))
    got_points = back[names.TOPIC_TUMOR_POSITION]
    assert np.allclose([[m.point.x, m.point.y, m.point.z] for m in got_points], sent_points)
    assert got_points[0].header.frame_id == 'iec_fixed'
    assert len(back[names.TOPIC_TABLE_TOP_POSE]) == 10
    assert back[names.TOPIC_TABLE_TOP_POSE][3].pose.position.x == pytest.approx(0.06)
    assert [m.message for m in back[names.TOPIC_CORRECTION_STATUS]] == ['settled']
    # A second, independent reader agrees on the count.
    assert mcap_count(bag) == sum(len(v) for v in back.values())
    # The metadata has the types, the definitions and the publishers' QoS.
    with AnyReader([bag], default_typestore=jazzy_typestore()) as reader:
        conns = {c.topic: c for c in reader.connections}
    assert conns[names.TOPIC_JOINT_STATES].msgtype == 'sensor_msgs/msg/JointState'
    assert 'float64[] position' in conns[names.TOPIC_JOINT_STATES].msgdef.data
    status_qos = conns[names.TOPIC_CORRECTION_STATUS].ext.offered_qos_profiles
    assert status_qos and 'TRANSIENT_LOCAL' in str(status_qos[0].durability)


def test_sigkill_loses_at_most_the_last_second(
        suite_process: Callable[..., NodeProcess], ros_node: object,
        spin_until: Callable[..., bool], tmp_path: Path) -> None:
    bag = tmp_path / 'killed'
    recorder = suite_process('couch_sim', 'couch_record', '--ros-args', '-p', f'output:={bag}',
                             '-p', 'discovery_period_s:=0.2')
    node = ros_node
    joints = node.create_publisher(JointState, names.TOPIC_JOINT_STATES, qos.STATE)
    # The recorder's own counts (/diagnostics, every second): what it had received when.
    # Its promise is about what it received, and on a busy machine it can receive later
    # than this process sends (it once stood 0.45 s behind beside two CPU-bound processes).
    reports: list[tuple[float, int]] = []

    def on_diagnostics(msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name == 'couch_record':
                values = {kv.key: kv.value for kv in status.values}
                count = values.get(f'count{names.TOPIC_JOINT_STATES}')
                if count is not None:
                    reports.append((time.monotonic(), int(count)))
    node.create_subscription(DiagnosticArray, names.TOPIC_DIAGNOSTICS, on_diagnostics, qos.STATE)
    assert spin_until(node, lambda: joints.get_subscription_count() > 0, 30), recorder.output()
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    sent_at: list[float] = []
    start = time.monotonic()
    k = 0
    try:
        while time.monotonic() - start < 4.0:
            q = np.full(6, 1e-5 * k)
            joints.publish(joint_state_to_msg(JointSample(
                HEXAPOD, q, stamp_ns=node.get_clock().now().nanoseconds)))
            sent_at.append(time.monotonic())
            k += 1
            executor.spin_once(timeout_sec=0.0)
            time.sleep(0.004)
    finally:
        executor.remove_node(node)
        executor.shutdown()
    killed_at = time.monotonic()
    import os
    os.killpg(recorder.pid, signal.SIGKILL)
    recorder.wait(timeout_s=10)
    everything = read_back(bag)
    back = everything[names.TOPIC_JOINT_STATES]
    # What remains is a prefix of what was sent, and holds everything the recorder had
    # received more than a second before the kill (a report that arrived before then was
    # published before then).
    assert [m.position[0] for m in back] == pytest.approx([1e-5 * i for i in range(len(back))])
    held = [count for at, count in reports if at < killed_at - 1.0]
    assert held, reports
    assert len(back) >= max(held), (len(back), reports, killed_at - start, len(sent_at))
    # A few hundred at about 250 Hz (fewer when the recorder shares a busy machine).
    assert max(held) > 100
    assert mcap_count(bag) == sum(len(v) for v in everything.values())
    # The bag folder holds the bag only: the split that was being written lived beside it,
    # and the next recorder in that folder clears it away.
    assert sorted(p.name for p in bag.iterdir() if p.name.startswith('.')) == []
    assert len(list(bag.parent.glob(f'.{bag.name}.recording-*'))) == 1
    from couch_sim.bags.storage import SplitBagWriter

    SplitBagWriter(bag.parent / 'next').close()
    assert list(bag.parent.glob(f'.{bag.name}.recording-*')) == []


def play(suite_process: Callable[..., NodeProcess], bag: Path, *params: str) -> NodeProcess:
    args = ['--ros-args', '-p', f'bag:={bag}']
    for p in params:
        args += ['-p', p]
    return suite_process('couch_sim', 'couch_replay', *args)


@pytest.mark.parametrize(('fixture', 'topics', 'count'), [
    ('rosbag2_py__sqlite3_talker', ['/topic'], 10),
    ('rosbag2_py__mcap_wbag', ['AAA', 'BBB', 'HHH'], 804 + 742 + 726),
])
def test_replays_rosbag2_bags(suite_process: Callable[..., NodeProcess], ros_node: object,
                              spin_until: Callable[..., bool], fixture: str,
                              topics: list[str], count: int) -> None:
    node = ros_node
    received: list[str] = []
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    deep = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                      reliability=ReliabilityPolicy.RELIABLE)
    for t in topics:
        node.create_subscription(String, t, lambda m: received.append(m.data), deep)
    # The replay waits for the subscriptions (then 0.5 s) before playing.
    player = play(suite_process, FIXTURES / fixture, 'delay_s:=0.5',
                  'wait_for_subscribers_s:=20.0', f'topics:={str(topics)}')
    assert player.wait(timeout_s=60) == 0, player.output()
    # Every message of every split file was played...
    assert f'replay done: {count} messages' in player.output(), player.output()
    # ...and arrived: all of them when they are spread out (the talker bags, 1 s apart); the
    # split bag's 2 272 messages all carry stamps within 411 ns, a burst that a loaded
    # machine's middleware may thin out.
    spin_until(node, lambda: len(received) >= count, 10)
    assert len(received) == count if count < 100 else len(received) >= 0.9 * count


@pytest.mark.parametrize(('fixture', 'match'), [
    ('rosbag2_tests__mcap_cdr_test', 'topic /(array|test)_topic: type test_msgs/msg/\\w+ is not installed'),
    ('rosbag2_tests__mcap_bag_with_topics_and_service_events', 'topic /test_service1/_service_event'),
    ('rosbag2_transport__mcap_test_bag_for_seek', 'topic topic1'),
])
def test_replay_refuses_what_it_cannot_play(suite_process: Callable[..., NodeProcess],
                                           fixture: str, match: str) -> None:
    import re
    player = play(suite_process, FIXTURES / fixture)
    assert player.wait(timeout_s=30) == 2, player.output()
    assert re.search(match, player.output()), player.output()


def test_replay_restamps_a_trace_and_keeps_its_timing(
        suite_process: Callable[..., NodeProcess], ros_node: object,
        spin_until: Callable[..., bool], tmp_path: Path) -> None:
    from couch_sim.bags.trace_to_bag import main as trace_to_bag
    trace = tmp_path / 'trace.csv'
    trace.write_text('time_s,x_mm,y_mm,z_mm\n' + ''.join(
        f'{0.05 * k:.2f},0,{5 * np.sin(0.3 * k):.4f},0\n' for k in range(60)))
    assert trace_to_bag([str(trace), '--format', 'csv', str(tmp_path / 'bag'),
                         '--start-time-ns', str(10**18)]) == 0
    node = ros_node
    arrivals: list[tuple[float, int]] = []
    node.create_subscription(
        PointStamped, names.TOPIC_TUMOR_POSITION,
        lambda m: arrivals.append((time.time(), m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)),
        qos.STATE)
    player = play(suite_process, tmp_path / 'bag', 'delay_s:=0.5', 'restamp:=true', 'rate:=2.0',
                  'wait_for_subscribers_s:=20.0')
    assert spin_until(node, lambda: len(arrivals) >= 60, 30), player.output()
    assert player.wait(timeout_s=30) == 0
    wall = np.array([a for a, _ in arrivals])
    stamps = np.array([s for _, s in arrivals]) * 1e-9
    assert np.abs(stamps - wall).max() < 2.0  # restamped to now, not 2001
    gaps = np.diff(wall)
    assert np.median(gaps) == pytest.approx(0.025, abs=0.003)  # 0.05 s at rate 2


def test_replay_loops_skips_and_publishes_the_clock(
        suite_process: Callable[..., NodeProcess], ros_node: object,
        spin_until: Callable[..., bool], tmp_path: Path) -> None:
    from rosgraph_msgs.msg import Clock

    from couch_sim.bags.trace_to_bag import main as trace_to_bag
    trace = tmp_path / 'trace.csv'
    trace.write_text('time_s,x_m,y_m,z_m\n' + ''.join(f'{0.1 * k:.1f},{k},0,0\n' for k in range(10)))
    assert trace_to_bag([str(trace), '--format', 'csv', str(tmp_path / 'bag'),
                         '--start-time-ns', str(10**18)]) == 0
    node = ros_node
    xs: list[float] = []
    clocks: list[int] = []
    node.create_subscription(PointStamped, names.TOPIC_TUMOR_POSITION,
                             lambda m: xs.append(m.point.x), qos.STATE)
    node.create_subscription(Clock, names.TOPIC_CLOCK,
                             lambda m: clocks.append(m.clock.sec * 10**9 + m.clock.nanosec),
                             qos.STATE_BEST_EFFORT)
    player = play(suite_process, tmp_path / 'bag', 'delay_s:=0.5', 'loop:=true',
                  'start_offset_s:=0.45', 'clock:=true', 'wait_for_subscribers_s:=20.0')
    assert spin_until(node, lambda: len(xs) >= 12, 20), player.output()
    # From 0.45 s on: samples 5..9, then again from the offset.
    assert xs[:10] == [5.0, 6.0, 7.0, 8.0, 9.0, 5.0, 6.0, 7.0, 8.0, 9.0]
    assert clocks and min(clocks) >= 10**18 + 450_000_000 and max(clocks) <= 10**18 + 900_000_000
    assert player.stop() == 0


def write_setpoint_and_tumour_bag(bag: Path, n: int, tumour: bool = True) -> None:
    """``n`` tumour positions (x = k mm; unless not ``tumour``) and ``n`` hexapod setpoints,
    20 ms apart."""
    from rclpy.serialization import serialize_message

    from couch_sim.bags.storage import SplitBagWriter
    with SplitBagWriter(bag, split_duration_s=10.0) as writer:
        if tumour:
            writer.add_topic(names.TOPIC_TUMOR_POSITION, 'geometry_msgs/msg/PointStamped')
        writer.add_topic(names.TOPIC_SETPOINT, 'sensor_msgs/msg/JointState')
        for k in range(n):
            t_ns = 10**18 + k * 20_000_000
            if tumour:
                point = PointStamped()
                point.header.frame_id = names.FRAME_ROOM
                point.point.x = k * 1e-3
                writer.write(names.TOPIC_TUMOR_POSITION, t_ns, serialize_message(point))
            setpoint = JointState(name=list(HEXAPOD), position=[0.0] * len(HEXAPOD))
            writer.write(names.TOPIC_SETPOINT, t_ns + 1, serialize_message(setpoint))


def test_replay_plays_command_topics_only_when_named(
        suite_process: Callable[..., NodeProcess], ros_node: object,
        spin_until: Callable[..., bool], tmp_path: Path) -> None:
    """A bag of setpoints and tumour positions: by default only the tumour positions are
    played, and the start line and /diagnostics name /couch/setpoint as left out; named in
    ``topics``, the setpoints are played, with a warning."""
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    from couch_interfaces.conversions import status_from_msg
    n = 10
    bag = tmp_path / 'bag'
    write_setpoint_and_tumour_bag(bag, n)
    node = ros_node
    # Best effort: the replay then has no acknowledgements to wait for at the end (Fast
    # DDS's heartbeat, every 3 s, asks for them) and exits right after its last message.
    best_effort = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                         reliability=ReliabilityPolicy.BEST_EFFORT)
    xs: list[float] = []
    setpoints: list[JointState] = []
    left_out: list[str] = []
    node.create_subscription(PointStamped, names.TOPIC_TUMOR_POSITION,
                             lambda m: xs.append(m.point.x), best_effort)
    node.create_subscription(JointState, names.TOPIC_SETPOINT, setpoints.append, best_effort)
    node.create_subscription(DiagnosticArray, names.TOPIC_DIAGNOSTICS, lambda m: left_out.extend(
        status_from_msg(x).values['left_out'] for x in m.status if x.name == 'couch_replay'),
        qos.STATE)

    # delay_s: the status goes out every second from the start, once before the last message.
    player = play(suite_process, bag, 'delay_s:=1.0', 'wait_for_subscribers_s:=20.0')
    assert spin_until(node, lambda: player.returncode is not None, 30), player.output()
    spin_until(node, lambda: False, 0.1)  # what is still on its way
    assert player.wait(timeout_s=5) == 0, player.output()
    assert f'replay done: {n} messages' in player.output(), player.output()  # of 2 n
    assert [round(x * 1e3) for x in xs] == list(range(n))
    assert setpoints == []
    start = next(line for line in player.output().splitlines() if 'playing ' in line)
    assert start.endswith('left out: /couch/setpoint (command topic: played only when named '
                          'in topics)'), start
    assert left_out and set(left_out) == {
        '/couch/setpoint (command topic: played only when named in topics)'}
    assert 'playing command topic' not in player.output()

    xs.clear()
    player = play(suite_process, bag, 'delay_s:=0.5', 'wait_for_subscribers_s:=20.0',
                  f'topics:=[{names.TOPIC_SETPOINT}]')
    assert spin_until(node, lambda: player.returncode is not None, 30), player.output()
    spin_until(node, lambda: False, 0.1)
    assert player.wait(timeout_s=5) == 0, player.output()
    assert f'replay done: {n} messages' in player.output(), player.output()
    assert [list(m.name) for m in setpoints] == [list(HEXAPOD)] * n
    assert xs == []
    assert 'left out: /patient/tumor_position (not in topics)' in player.output()
    assert re.search(r'WARN.*playing command topic\(s\) /couch/setpoint, as topics names them',
                     player.output()), player.output()


def test_replay_of_command_topics_alone_stops_at_start(
        suite_process: Callable[..., NodeProcess], tmp_path: Path) -> None:
    bag = tmp_path / 'bag'
    write_setpoint_and_tumour_bag(bag, 3, tumour=False)
    player = play(suite_process, bag)
    assert player.wait(timeout_s=30) == 2, player.output()
    assert re.search(r'cannot start: .*/bag: nothing to play: the bag has only command topics '
                     r'\(/couch/setpoint\)', player.output()), player.output()


def test_recorder_gets_every_message_a_replay_plays(
        suite_process: Callable[..., NodeProcess], tmp_path: Path) -> None:
    """couch_record, then couch_replay with its defaults: all N of N messages in the bag.

    The recorder subscribes only once it has discovered the replay's publisher, so a replay
    that played at once lost its first message(s); by default it now waits for a subscriber.
    """
    from couch_sim.bags.trace_to_bag import main as trace_to_bag
    n = 40
    trace = tmp_path / 'trace.csv'
    trace.write_text('time_s,x_mm,y_mm,z_mm\n' + ''.join(
        f'{0.05 * k:.2f},{k},0,0\n' for k in range(n)))
    assert trace_to_bag([str(trace), '--format', 'csv', str(tmp_path / 'trace'),
                         '--start-time-ns', str(10**18)]) == 0
    bag = tmp_path / 'recorded'
    recorder = suite_process('couch_sim', 'couch_record', '--ros-args', '-p', f'output:={bag}')
    assert recorder.wait_for_line('recording to', timeout_s=60), recorder.output()
    player = play(suite_process, tmp_path / 'trace')
    assert player.wait(timeout_s=60) == 0, player.output()
    assert f'replay done: {n} messages' in player.output(), player.output()
    # Its last line gives the tail of the lateness, the late messages and the collector's
    # runs (whose walks of the start-up heap it froze before playing).
    assert re.search(r'p99\.9 [\d.]+ ms, \d+ more than 1 ms late; collector gen0 \d+',
                     player.output()), player.output()
    assert recorder.stop() == 0, recorder.output()
    got = read_back(bag)[names.TOPIC_TUMOR_POSITION]
    assert [round(m.point.x * 1e3) for m in got] == list(range(n)), recorder.output()


def test_a_recorder_held_up_past_what_the_middleware_holds_counts_every_message_it_lost(
        suite_process: Callable[..., NodeProcess], ros_node: object,
        spin_until: Callable[..., bool], tmp_path: Path) -> None:
    """A recorder stopped while 3 000 poses are published by a writer that keeps the last
    100 (the room's state QoS) gets a few hundred of them (the shared-memory port and the
    writer's history hold no more). Every one it never got is counted, from the
    middleware's message-lost events: received + lost is what was sent, on /diagnostics
    and by topic, and the bag holds what was received."""
    import os

    sent = 3000
    bag = tmp_path / 'held_up'
    recorder = suite_process('couch_sim', 'couch_record', '--ros-args', '-p', f'output:={bag}',
                             '-p', 'discovery_period_s:=0.2')
    node = ros_node
    poses = node.create_publisher(PoseStamped, names.TOPIC_TABLE_TOP_POSE, qos.STATE)
    reports: list[dict[str, str]] = []

    def on_diagnostics(msg: DiagnosticArray) -> None:
        reports.extend({kv.key: kv.value for kv in status.values} for status in msg.status
                       if status.name == 'couch_record')
    node.create_subscription(DiagnosticArray, names.TOPIC_DIAGNOSTICS, on_diagnostics, qos.STATE)
    assert spin_until(node, lambda: poses.get_subscription_count() > 0 and reports, 60), \
        recorder.output()
    os.killpg(recorder.pid, signal.SIGSTOP)
    try:
        for k in range(sent):
            msg = PoseStamped()
            msg.header.frame_id = 'iec_fixed'
            msg.header.stamp.sec = 1 + k
            poses.publish(msg)
    finally:
        os.killpg(recorder.pid, signal.SIGCONT)
    topic = names.TOPIC_TABLE_TOP_POSE

    def counted() -> bool:
        last = reports[-1]
        return int(last.get(f'count{topic}', '0')) + int(last.get(f'lost{topic}', '0')) >= sent
    assert spin_until(node, lambda: bool(reports) and counted(), 30), \
        (reports[-1], recorder.output()[-2000:])
    last = reports[-1]
    got, lost = int(last[f'count{topic}']), int(last[f'lost{topic}'])
    print(f'\nheld-up recorder: {sent} sent, {got} received, {lost} lost')
    assert got + lost == sent and lost > 0, last
    assert int(last['lost']) >= lost
    assert recorder.stop() == 0, recorder.output()
    # The bag holds what was received, in order, the last message among them.
    seconds = [m.header.stamp.sec for m in read_back(bag)[topic]]
    assert len(seconds) == got and seconds == sorted(seconds) and seconds[-1] == sent


def test_recorder_takes_a_backlog_in_batches_and_loses_none_of_it(
        suite_process: Callable[..., NodeProcess], ros_node: object,
        spin_until: Callable[..., bool], tmp_path: Path) -> None:
    """A recorder held up (here: stopped) while 400 messages arrive takes them in batches
    (``largest_batch``) when it runs again, and loses none: one message per executor
    wake-up left it seconds behind at the room's rates.

    Idle, all 400 come in one callback. The middleware's receiving thread hands the backlog
    on while the callback drains it, though, and on a loaded machine the callback can catch
    up with it: CI once saw 243 and then the rest. So the bound is a quarter of the
    backlog, which one message per wake-up (a batch of 1) is far from."""
    import os

    bag = tmp_path / 'backlog'
    recorder = suite_process('couch_sim', 'couch_record', '--ros-args', '-p', f'output:={bag}',
                             '-p', 'discovery_period_s:=0.2')
    node = ros_node
    # A writer that keeps the whole backlog (the room's keep the last 100): while the
    # recorder is stopped the messages wait in its shared-memory port, and where they did
    # not (a run on a loaded machine recorded only the last 100), the writer resends them
    # from its history when the recorder runs again. The test is of the recorder's batches.
    backlog_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                             reliability=ReliabilityPolicy.RELIABLE)
    poses = node.create_publisher(PoseStamped, names.TOPIC_TABLE_TOP_POSE, backlog_qos)
    batches: list[int] = []

    def on_diagnostics(msg: DiagnosticArray) -> None:
        batches.extend(int(kv.value) for status in msg.status if status.name == 'couch_record'
                       for kv in status.values if kv.key == 'largest_batch')
    node.create_subscription(DiagnosticArray, names.TOPIC_DIAGNOSTICS, on_diagnostics, qos.STATE)
    assert spin_until(node, lambda: poses.get_subscription_count() > 0 and batches, 60), \
        recorder.output()
    # 400: fewer than the middleware's shared-memory port holds for a reader that is not
    # running (512 by default), which would drop the rest before the recorder saw them.
    os.killpg(recorder.pid, signal.SIGSTOP)
    try:
        for k in range(400):
            msg = PoseStamped()
            msg.header.frame_id = 'iec_fixed'
            msg.header.stamp.sec = 1 + k
            poses.publish(msg)
            if k % 100 == 99:
                spin_until(node, lambda: False, 0.05)  # the middleware hands them on
    finally:
        os.killpg(recorder.pid, signal.SIGCONT)
    assert spin_until(node, lambda: bool(batches) and batches[-1] >= 100, 30), \
        (batches[-5:], recorder.output())
    recorder.stop()
    with AnyReader([bag]) as reader:
        connections = [c for c in reader.connections if c.topic == names.TOPIC_TABLE_TOP_POSE]
        seconds = sorted(reader.deserialize(raw, c.msgtype).header.stamp.sec
                         for c, _, raw in reader.messages(connections=connections))
    assert seconds == list(range(1, 401)), (len(seconds), recorder.returncode, recorder.output()[-2000:])
