"""Reading respiratory traces: the real files, and every malformed-input error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from couch_sim.bags.traces import load_trace
from couch_sim.errors import TraceFormatError

DATA = Path(__file__).resolve().parents[2] / 'data' / 'traces'
KIM = DATA / 'kim' / 'LiverTraj_RegularBreathing70s_robot.txt'
EXT = DATA / 'extmarker' / '201205101519-LAC-1-T-222-6.csv'


def test_kim_trace_in_metres_and_iec_axes() -> None:
    trace = load_trace(KIM, 'kim')
    assert trace.t_s[0] == 0.0 and np.allclose(np.diff(trace.t_s), 0.2)
    assert trace.duration_s == pytest.approx(202.2, abs=0.01)
    ptp_mm = np.ptp(trace.position_m, axis=0) * 1e3
    assert ptp_mm == pytest.approx([2.25, 10.37, 3.07], abs=0.02)  # the data README's figures


def test_hexa_variant_has_its_own_period_and_sign() -> None:
    hexa = load_trace(DATA / 'kim' / 'hexa_LiverTraj_BaselineWanderWithCardiac70s_robot.txt', 'kim')
    assert np.diff(hexa.t_s)[0] == pytest.approx(0.0225)
    plain = load_trace(DATA / 'kim' / 'LiverTraj_BaselineWanderWithCardiac70s_robot.txt', 'kim')
    assert np.ptp(hexa.position_m, axis=0) == pytest.approx(np.ptp(plain.position_m, axis=0), abs=2e-4)


def test_extmarker_drops_its_terminator_and_uses_frames() -> None:
    trace = load_trace(EXT, 'extmarker')
    assert np.all(trace.position_m[0] == 0.0)  # displacement from the first sample
    assert trace.t_s[-1] == pytest.approx(13317 / 60.0)
    assert np.abs(trace.position_m).max() < 0.05  # the zero terminator row is gone


def write(tmp_path: Path, text: str, name: str = 'trace.txt') -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(('fmt', 'text', 'line', 'match'), [
    ('kim', '0 0 0 0 0 0 0\n0.2 1 2 x 0 0 0\n', 2, 'column 4 is not a number'),
    ('kim', '0 0 0 0 0 0 0\n0.2 1,5 2 3 0 0 0\n', 2, 'decimal comma'),
    ('kim', '0 1 1 1 0 0 0\n0.2 1 2 3 0 0 0\n0.1 1 2 3 0 0 0\n', 3, 'time does not increase'),
    ('kim', '0 1 1 1 0 0 0\n0.2 1 2 3 0 0 0\n0 0 0 0 0 0 0\n', 3, 'terminator'),
    ('kim', '0 1 1 1 0 0 0\n0.2 1 2\n', 2, 'expected 7 columns'),
    ('kim', '0 1 1 1 0 0 0\n0.2 nan 2 3 0 0 0\n', 2, 'not finite'),
    ('extmarker', '"Frame";"Timestamp";"x";"y";"z"\n0;0;1,0;2,0;3,0\n7;1;1.5;2,0;3,0\n', 3,
     'decimal point'),
    ('extmarker', '"Frame";"Timestamp";"x";"y";"z"\n0;0;1,0;2,0;3,0\n0;0;0;0;0\n7;1;1,5;2,0;3,0\n',
     3, 'terminator row before the end'),
    ('extmarker', '"Frame";"Timestamp";"x";"y";"z"\n7;0;1,0;2,0;3,0\n6;1;1,5;2,0;3,0\n', 3,
     'time does not increase'),
    ('csv', 'time_s,x_mm,y_mm,z_mm\n0,1,2,3\n0.1,1,2,3,5\n', 3, 'a decimal comma'),
    ('csv', 'time,x,y,z\n0,1,2,3\n', 1, 'expected the header'),
])
def test_malformed_files_name_the_line(tmp_path: Path, fmt: str, text: str, line: int,
                                       match: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(TraceFormatError, match=match) as info:
        load_trace(path, fmt)  # type: ignore[arg-type]
    assert info.value.line == line
    assert f'{path}:{line}' in str(info.value)


def test_csv_round_trip_and_axes_map(tmp_path: Path) -> None:
    path = write(tmp_path, 'time_s,x_m,y_m,z_m\n1.0,0.001,0.002,0.003\n1.1,0.002,0.004,0.006\n')
    trace = load_trace(path, 'csv', axes_map=('-z', 'x', 'y'))
    assert trace.t_s.tolist() == pytest.approx([0.0, 0.1])
    assert trace.position_m[1].tolist() == pytest.approx([-0.006, 0.002, 0.004])
    with pytest.raises(TraceFormatError, match='axes map entry'):
        load_trace(path, 'csv', axes_map=('w', 'x', 'y'))


def test_missing_file_and_unknown_format(tmp_path: Path) -> None:
    with pytest.raises(TraceFormatError, match='no such file'):
        load_trace(tmp_path / 'none.txt', 'kim')
    with pytest.raises(TraceFormatError, match='unknown format'):
        load_trace(KIM, 'matlab')  # type: ignore[arg-type]


def write_point_bag(path: Path, times_s, positions_m, topic: str = '/patient/tumor_position',
                    msgtype: str = 'geometry_msgs/msg/PointStamped') -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    Point = store.types['geometry_msgs/msg/Point']
    PointStamped = store.types['geometry_msgs/msg/PointStamped']
    Header = store.types['std_msgs/msg/Header']
    Time = store.types['builtin_interfaces/msg/Time']
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection(topic, msgtype, typestore=store)
        for t, p in zip(times_s, positions_m):
            ns = int(round(t * 1e9)) + 1_700_000_000 * 10**9
            msg = PointStamped(Header(Time(ns // 10**9, ns % 10**9), 'iec_fixed'), Point(*p))
            writer.write(conn, ns, store.serialize_cdr(msg, msgtype))


def test_trace_from_a_bag(tmp_path: Path) -> None:
    from couch_sim.bags.traces import load_trace_bag

    t = np.arange(0.0, 2.0, 0.2)
    pos = np.column_stack([t * 1e-3, 2 * t * 1e-3, -t * 1e-3])
    write_point_bag(tmp_path / 'bag', t, pos)
    trace = load_trace_bag(tmp_path / 'bag')
    assert trace.t_s == pytest.approx(t)
    assert trace.position_m == pytest.approx(pos)
    write_point_bag(tmp_path / 'other', t, pos, topic='/elsewhere')
    with pytest.raises(TraceFormatError, match='no topic /patient/tumor_position'):
        load_trace_bag(tmp_path / 'other')
    with pytest.raises(TraceFormatError, match='cannot open the bag'):
        load_trace_bag(tmp_path / 'missing')


def test_format_error_survives_pickling() -> None:
    # The benchmarks read traces in a multiprocessing pool, which pickles the error back.
    import pickle
    err = pickle.loads(pickle.dumps(TraceFormatError('trace.txt', 3, 'expected 7 columns')))
    assert (err.path, err.line, err.reason) == ('trace.txt', 3, 'expected 7 columns')
    assert str(err) == 'trace.txt:3: expected 7 columns'
