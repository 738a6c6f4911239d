"""Split bag writer, bag source on rosbag2's own fixtures, trace import, report (no ROS)."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader

from couch_sim.bags.report import main as report_main
from couch_sim.bags.storage import (
    BagSource,
    SplitBagWriter,
    jazzy_typestore,
    read_ahead,
    read_stamp_ns,
    restamp_cdr,
    select_topics,
)
from couch_sim.bags.trace_to_bag import main as trace_to_bag
from couch_sim.errors import BagError

DATA = Path(__file__).resolve().parents[2] / 'data'
FIXTURES = DATA / 'rosbag2_fixtures'
STORE = jazzy_typestore()
STRING = 'std_msgs/msg/String'


def string_cdr(text: str) -> bytes:
    return bytes(STORE.serialize_cdr(STORE.types[STRING](text), STRING))


def read_all(path: Path) -> list[tuple[str, int, object]]:
    with AnyReader([path], default_typestore=STORE) as reader:
        return [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_split_writer_round_trip(tmp_path: Path, storage: str) -> None:
    bag = tmp_path / 'bag'
    with SplitBagWriter(bag, storage, split_duration_s=1.0) as writer:
        writer.add_topic('/a', STRING)
        for k in range(25):
            writer.write('/a', 10**18 + k * 200_000_000, string_cdr(f'm{k}'))
            if k == 12:
                writer.add_topic('/late', STRING)  # a topic that appears later
                writer.write('/late', 10**18 + k * 200_000_000 + 1, string_cdr('late'))
    suffix = '.mcap' if storage == 'mcap' else '.db3'
    assert sorted(p.name for p in bag.iterdir()) == sorted(
        ['metadata.yaml', *(f'bag_{i}{suffix}' for i in range(5))])
    rows = read_all(bag)
    assert [m.data for t, _, m in rows if t == '/a'] == [f'm{k}' for k in range(25)]
    assert [m.data for t, _, m in rows if t == '/late'] == ['late']


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_a_bag_of_one_split_with_offered_qos_reads_whole(tmp_path: Path, storage: str) -> None:
    """The first split's metadata.yaml named the topics with a bare stand-in (no offered QoS,
    no type hash): rosbags matched none of the mcap's channels to them and read a recorded
    backlog of 400 messages as none (test_recording, twice in a bare clone)."""
    from rosbags.rosbag2.metadata import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    never = QosTime(9223372036, 854775807)
    qos = Qos(QosHistory.UNKNOWN, 0, QosReliability.RELIABLE, QosDurability.VOLATILE, never,
              never, QosLiveliness.AUTOMATIC, never, False)
    bag = tmp_path / 'bag'
    with SplitBagWriter(bag, storage, split_duration_s=10.0) as writer:
        writer.add_topic('/a', STRING, [qos])
        for k in range(400):
            writer.write('/a', 10**18 + k * 1_000_000, string_cdr(f'm{k}'))
    assert len(list(bag.glob('bag_*'))) == 1
    assert [m.data for _, _, m in read_all(bag)] == [f'm{k}' for k in range(400)]


def test_unclosed_split_is_lost_but_the_rest_reads(tmp_path: Path) -> None:
    bag = tmp_path / 'bag'
    writer = SplitBagWriter(bag, split_duration_s=1.0)
    writer.add_topic('/a', STRING)
    for k in range(23):  # 4.4 s: four closed splits and an open one
        writer.write('/a', 10**18 + k * 200_000_000, string_cdr(f'm{k}'))
    rows = read_all(bag)  # as a SIGKILL would leave it
    assert [m.data for _, _, m in rows] == [f'm{k}' for k in range(20)]
    import mcap.reader
    from mcap_ros2.decoder import DecoderFactory

    count = 0
    for f in sorted(bag.glob('*.mcap')):
        with f.open('rb') as fh:
            count += sum(1 for _ in mcap.reader.make_reader(
                fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert count == 20
    writer.close()


def test_writer_refusals(tmp_path: Path) -> None:
    (tmp_path / 'exists').mkdir()
    with pytest.raises(BagError, match='exists'):
        SplitBagWriter(tmp_path / 'exists')
    with pytest.raises(BagError, match='unknown storage'):
        SplitBagWriter(tmp_path / 'b', storage='hdf5')
    with SplitBagWriter(tmp_path / 'c') as writer:
        with pytest.raises(BagError, match='not a Jazzy message type'):
            writer.add_topic('/x', 'my_msgs/msg/Thing')
        with pytest.raises(BagError, match='was not added'):
            writer.write('/y', 1, b'')


@pytest.mark.parametrize(('fixture', 'counts'), [
    ('rosbag2_py__mcap_talker', {'/topic': 10, '/rosout': 10}),
    ('rosbag2_py__sqlite3_talker', {'/topic': 10, '/rosout': 10}),
    ('rosbag2_py__mcap_wbag', {'AAA': 804, 'HHH': 726}),
    ('rosbag2_py__sqlite3_wbag', {'AAA': 804, 'HHH': 726}),
    ('rosbag2_tests__mcap_cdr_test', {'/array_topic': 4, '/test_topic': 3}),
    ('rosbag2_tests__sqlite3_cdr_test', {'/array_topic': 4, '/test_topic': 3}),
    ('ros2bag__empty_bag', {}),
])
def test_source_reads_rosbag2_fixtures(fixture: str, counts: dict[str, int]) -> None:
    source = BagSource(FIXTURES / fixture)
    read: dict[str, int] = {}
    times = []
    for t_ns, topic, _, _ in source.messages():
        read[topic] = read.get(topic, 0) + 1
        times.append(t_ns)
    for topic, n in counts.items():
        assert read[topic] == n
    assert times == sorted(times)


@pytest.mark.parametrize(('fixture', 'match'), [
    ('rosbag2_tests__mcap_bag_with_topics_and_service_events',
     'topic /test_service1/_service_event: the definition .* does not parse'),
    ('rosbag2_tests__sqlite3_bag_with_topics_and_service_events',
     'topic /test_service1/_service_event: type .* is unknown here'),
    ('rosbag2_transport__mcap_test_bag_for_seek', "topic topic1: type name 'test_msgs/BasicTypes'"),
])
def test_source_names_the_topic_it_cannot_read(fixture: str, match: str) -> None:
    with pytest.raises(BagError, match=match):
        BagSource(FIXTURES / fixture)


def test_source_selects_topics_and_refuses_unknown_ones() -> None:
    source = BagSource(FIXTURES / 'rosbag2_py__mcap_talker', ['/topic'])
    assert {t for _, t, _, _ in source.messages()} == {'/topic'}
    with pytest.raises(BagError, match="no topic \\['/nope'\\]"):
        BagSource(FIXTURES / 'rosbag2_py__mcap_talker', ['/nope'])
    with pytest.raises(BagError, match='not a rosbag2 bag'):
        BagSource(FIXTURES)


BAG_TOPICS = ('/patient/tumor_position', '/couch/setpoint', '/couch/joint_states')
HELD_BACK = ('/couch/setpoint', '/couch/reference_pose')


def test_selection_without_names_plays_all_but_the_held_back_topics() -> None:
    assert select_topics(BAG_TOPICS, (), HELD_BACK) == (
        ('/patient/tumor_position', '/couch/joint_states'), (), ('/couch/setpoint',))
    # Nothing held back: every topic, as before.
    assert select_topics(BAG_TOPICS).played == BAG_TOPICS
    # Only held-back topics: nothing played, and the selection says why.
    only = select_topics(('/couch/reference_pose', '/couch/setpoint'), (), HELD_BACK)
    assert only.played == ()
    assert only.held_back == ('/couch/reference_pose', '/couch/setpoint')
    assert select_topics((), (), HELD_BACK) == ((), (), ())


def test_selection_plays_the_named_topics_held_back_or_not() -> None:
    """Named: played, whatever they are; the others are left out as not named (bag order)."""
    assert select_topics(BAG_TOPICS, ['/couch/joint_states', '/couch/setpoint'], HELD_BACK) == (
        ('/couch/setpoint', '/couch/joint_states'), ('/patient/tumor_position',), ())
    assert select_topics(BAG_TOPICS, ['/patient/tumor_position'], HELD_BACK) == (
        ('/patient/tumor_position',), ('/couch/setpoint', '/couch/joint_states'), ())


def test_selection_refuses_a_name_not_in_the_bag() -> None:
    with pytest.raises(BagError, match=r"no topic \['/couch/reference_pose'\] in the bag \(it has "
                                       r"\['/couch/joint_states', "):
        select_topics(BAG_TOPICS, ['/couch/reference_pose'], HELD_BACK)


def test_source_holds_back_topics_unless_named(tmp_path: Path) -> None:
    bag = tmp_path / 'bag'
    with SplitBagWriter(bag, split_duration_s=10.0) as writer:
        for topic in ('/a', '/held'):
            writer.add_topic(topic, STRING)
        for k in range(4):
            writer.write('/a', 10**18 + 2 * k, string_cdr(f'a{k}'))
            writer.write('/held', 10**18 + 2 * k + 1, string_cdr(f'held{k}'))
    source = BagSource(bag, held_back=['/held'])
    assert source.selection == (('/a',), (), ('/held',))
    assert list(source.topics) == ['/a']
    assert [t for _, t, _, _ in source.messages()] == ['/a'] * 4
    named = BagSource(bag, ['/held'], held_back=['/held'])
    assert named.selection == (('/held',), ('/a',), ())
    assert [t for _, t, _, _ in named.messages()] == ['/held'] * 4
    assert [t for _, t, _, _ in BagSource(bag).messages()] == ['/a', '/held'] * 4


def test_read_ahead_gives_every_message_of_a_bag_in_order() -> None:
    """The replay's read-ahead thread changes nothing of what is played."""
    source = BagSource(FIXTURES / 'rosbag2_py__mcap_talker')
    expected = list(source.messages())
    assert expected and list(read_ahead(source.messages(), depth=3)) == expected


def test_read_ahead_stays_within_its_depth_and_stops_when_the_player_does() -> None:
    taken: list[int] = []
    stopped = threading.Event()

    def counting() -> Iterator[int]:
        try:
            for k in range(10_000):
                taken.append(k)
                yield k
        finally:
            stopped.set()

    stream = read_ahead(counting(), depth=5)
    assert [next(stream) for _ in range(3)] == [0, 1, 2]
    # Three handed over, five waiting and one in the reader's hand, at most.
    assert len(taken) <= 3 + 5 + 1
    stream.close()  # the player stops early: the reader ends too
    assert stopped.wait(2.0)


def test_read_ahead_raises_the_source_failure_where_its_item_would_have_come() -> None:
    def failing() -> Iterator[int]:
        yield 1
        raise BagError('chunk 2 is corrupt')

    stream = read_ahead(failing())
    assert next(stream) == 1
    with pytest.raises(BagError, match='chunk 2 is corrupt'):
        next(stream)
    with pytest.raises(ValueError, match='depth >= 1'):
        read_ahead([1], depth=0)


def test_restamp_rewrites_only_the_stamp() -> None:
    t = STORE.types
    msg = t['geometry_msgs/msg/PointStamped'](
        t['std_msgs/msg/Header'](t['builtin_interfaces/msg/Time'](12, 345), 'iec_fixed'),
        t['geometry_msgs/msg/Point'](1.0, 2.0, 3.0))
    raw = bytes(STORE.serialize_cdr(msg, 'geometry_msgs/msg/PointStamped'))
    assert read_stamp_ns(raw) == 12 * 10**9 + 345
    out = STORE.deserialize_cdr(restamp_cdr(raw, 1_700_000_000_123_456_789),
                                'geometry_msgs/msg/PointStamped')
    assert (out.header.stamp.sec, out.header.stamp.nanosec) == (1_700_000_000, 123_456_789)
    assert (out.header.frame_id, out.point.x, out.point.z) == ('iec_fixed', 1.0, 3.0)


def test_trace_to_bag_and_its_refusals(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    kim = DATA / 'traces' / 'kim' / 'LiverTraj_LargeSI70s_robot.txt'
    assert trace_to_bag([str(kim), '--format', 'kim', str(tmp_path / 'bag'),
                         '--start-time-ns', str(10**18)]) == 0
    rows = read_all(tmp_path / 'bag')
    assert len(rows) == 1012 and rows[0][0] == '/patient/tumor_position'
    assert rows[1][2].header.stamp.sec == 10**9 and rows[1][2].header.stamp.nanosec == 200_000_000
    assert rows[1][2].header.frame_id == 'iec_fixed'
    assert rows[1][2].point.y == pytest.approx(-1.1229e-3)
    bad = tmp_path / 'bad.txt'
    bad.write_text('0 0 0 0 0 0 0\n0.2 1,5 2 3 0 0 0\n')
    assert trace_to_bag([str(bad), '--format', 'kim', str(tmp_path / 'out')]) == 2
    assert 'bad.txt:2: decimal comma' in capsys.readouterr().err
    assert not (tmp_path / 'out').exists()  # nothing half-written
    assert trace_to_bag([str(kim), '--format', 'kim', str(tmp_path / 'bag')]) == 2
    assert 'exists' in capsys.readouterr().err
    # --duration-s keeps the head of the trace: samples at 0, 0.2, ..., 10 s.
    assert trace_to_bag([str(kim), '--format', 'kim', str(tmp_path / 'head'),
                         '--duration-s', '10']) == 0
    assert len(read_all(tmp_path / 'head')) == 51
    for bad_duration in ('0', '-1', 'nan', 'inf'):
        with pytest.raises(SystemExit) as exit_info:
            trace_to_bag([str(kim), '--format', 'kim', str(tmp_path / 'never'),
                          '--duration-s', bad_duration])
        assert exit_info.value.code == 2
        assert '--duration-s must be a finite number > 0' in capsys.readouterr().err
    assert not (tmp_path / 'never').exists()


def test_report_summarizes_tracking_and_setup(tmp_path: Path) -> None:
    t = STORE.types
    bag = tmp_path / 'bag'

    def header(ns: int) -> object:
        return t['std_msgs/msg/Header'](t['builtin_interfaces/msg/Time'](ns // 10**9, ns % 10**9),
                                        'iec_fixed')

    with SplitBagWriter(bag) as writer:
        writer.add_topic('/patient/tumor_position', 'geometry_msgs/msg/PointStamped')
        writer.add_topic('/couch/tracking_error', 'geometry_msgs/msg/Vector3Stamped')
        writer.add_topic('/couch/correction_status', 'diagnostic_msgs/msg/DiagnosticStatus')
        for k in range(50):
            ns = 10**18 + k * 10**8
            p = t['geometry_msgs/msg/PointStamped'](header(ns), t['geometry_msgs/msg/Point'](0.0, 0.004, 0.0))
            e = t['geometry_msgs/msg/Vector3Stamped'](header(ns), t['geometry_msgs/msg/Vector3'](0.0, 0.001, 0.0))
            writer.write('/patient/tumor_position', ns, bytes(STORE.serialize_cdr(p, 'geometry_msgs/msg/PointStamped')))
            writer.write('/couch/tracking_error', ns, bytes(STORE.serialize_cdr(e, 'geometry_msgs/msg/Vector3Stamped')))
        kv = t['diagnostic_msgs/msg/KeyValue']
        status = t['diagnostic_msgs/msg/DiagnosticStatus'](
            0, 'couch_controller/correction', 'settled', 'hexapod',
            [kv('result', 'settled'), kv('residual_mm', '0.05'), kv('residual_deg', '0.003')])
        writer.write('/couch/correction_status', 10**18 + 6 * 10**9,
                     bytes(STORE.serialize_cdr(status, 'diagnostic_msgs/msg/DiagnosticStatus')))
    assert report_main([str(bag), '--out', str(tmp_path / 'report')]) == 0
    summary = json.loads((tmp_path / 'report' / 'summary.json').read_text())
    assert summary['tracking']['e_rms_static_mm'] == pytest.approx(4.0)
    assert summary['tracking']['e_rms_tracking_mm'] == pytest.approx(1.0)
    assert summary['tracking']['reduction'] == pytest.approx(0.75)
    assert summary['setup']['final_residual_mm'] == pytest.approx(0.05)
    assert summary['topics']['/patient/tumor_position']['count'] == 50
    assert summary['duration_s'] == pytest.approx(6.0)
    assert {'tumour.png', 'tracking_error.png'} <= set(summary['plots'])
    assert (tmp_path / 'report' / 'tumour.png').stat().st_size > 1000
    assert report_main([str(tmp_path / 'nothing'), '--out', str(tmp_path / 'r2')]) == 2
