"""Respiratory tumour-motion traces: reading the formats of the shipped traces (``data/traces`` in the checkout).

A :class:`Trace` is a tumour displacement from its planned position over time, in metres in
``iec_fixed`` axes (x lateral, y longitudinal toward the gantry, z vertical up), with
strictly increasing sample times in seconds from the trace's start.

Formats (see the data README for their provenance):

- ``kim``: the KIM robot traces, no header, whitespace-separated ``time_s x_mm y_mm z_mm``
  followed by three rotations (ignored; they are zero), IEC axes. The ``hexa_*`` variant
  (first line ``trajectory``, three tab-separated columns, no time, nominally 50 Hz but
  0.0225 s fits its upstream analysis, first column negated relative to IEC) is read too.
- ``extmarker``: external-marker CSV, ``"Frame";"Timestamp";"x";"y";"z"``, separator ``;``,
  decimal comma, time = Frame / 60 s (the Timestamp column has garbage in gap-filled rows and
  is ignored), camera-frame positions in mm; the all-zero terminator row that ends every file
  is dropped. Positions become displacements from the first sample; the default axes map
  takes camera x, y, z as lateral, longitudinal, vertical (z carries the breathing).
- ``csv``: this project's own plain format, a header ``time_s,x_m,y_m,z_m`` (or
  ``time_s,x_mm,y_mm,z_mm``) and comma-separated rows with decimal points.

Malformed input raises :class:`TraceFormatError` naming the file, the line and what is wrong
(a bad number, a decimal comma where a point is expected, a zero terminator row where none
belongs, time not increasing); nothing is returned half-read. Pure code, no ROS.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from couch_sim.errors import TraceFormatError

TraceFormat = Literal['kim', 'extmarker', 'csv']
FORMATS: tuple[TraceFormat, ...] = ('kim', 'extmarker', 'csv')

#: Sample period of the ``hexa_*`` KIM files, s (0.0225 s fits the upstream analysis).
HEXA_SAMPLE_S = 0.0225
#: Frame rate of the external-marker camera, frames per second.
EXTMARKER_FRAME_RATE_HZ = 60.0
#: Default axes map: the source column feeding iec x, y, z (a leading '-' negates).
DEFAULT_AXES_MAP = ('x', 'y', 'z')

_DECIMAL_COMMA = re.compile(r'^[+-]?\d+,\d+$')


@dataclass(frozen=True)
class Trace:
    """Tumour displacement ``position_m`` (n, 3) at times ``t_s`` (n,), iec_fixed axes."""

    name: str
    t_s: np.ndarray
    position_m: np.ndarray

    def __post_init__(self) -> None:
        if self.t_s.ndim != 1 or self.position_m.shape != (self.t_s.size, 3):
            raise ValueError(f'trace {self.name}: t_s (n,) and position_m (n, 3) expected, '
                             f'got {self.t_s.shape} and {self.position_m.shape}')
        if self.t_s.size < 2:
            raise ValueError(f'trace {self.name}: at least two samples are needed')
        if not (np.all(np.isfinite(self.t_s)) and np.all(np.isfinite(self.position_m))):
            raise ValueError(f'trace {self.name}: non-finite values')
        if np.any(np.diff(self.t_s) <= 0.0):
            raise ValueError(f'trace {self.name}: sample times must increase strictly')

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    def position_at(self, t_s: np.ndarray | float) -> np.ndarray:
        """Linearly interpolated displacement at ``t_s`` (held beyond the ends)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        out = np.column_stack([np.interp(t, self.t_s, self.position_m[:, k]) for k in range(3)])
        return out if np.ndim(t_s) else out[0]

    def head(self, duration_s: float) -> Trace:
        """The first ``duration_s`` of the trace."""
        keep = self.t_s <= self.t_s[0] + duration_s + 1e-9
        return Trace(self.name, self.t_s[keep], self.position_m[keep])


def rms_3d_mm(vectors_m: np.ndarray) -> float:
    """RMS of the 3D length of (n, 3) vectors in m, as mm (NaN for none): e_RMS."""
    v = np.asarray(vectors_m, dtype=float).reshape(-1, 3)
    return float(np.sqrt((v**2).sum(axis=1).mean()) * 1e3) if len(v) else float('nan')


def _number(token: str, path: Path, line: int, column: str) -> float:
    if _DECIMAL_COMMA.match(token):
        raise TraceFormatError(path, line, f'decimal comma in {column} ({token!r}); this '
                               'format uses a decimal point')
    try:
        value = float(token)
    except ValueError:
        raise TraceFormatError(path, line, f'{column} is not a number: {token!r}') from None
    if not math.isfinite(value):
        raise TraceFormatError(path, line, f'{column} is not finite: {token!r}')
    return value


def _check_time(t_s: Sequence[float], lines: Sequence[int], path: Path) -> None:
    for k in range(1, len(t_s)):
        if not t_s[k] > t_s[k - 1]:
            raise TraceFormatError(path, lines[k], f'time does not increase ({t_s[k]:g} s after '
                                   f'{t_s[k - 1]:g} s on line {lines[k - 1]})')


def _apply_axes_map(xyz: np.ndarray, axes_map: Sequence[str], path: Path) -> np.ndarray:
    if len(axes_map) != 3:
        raise TraceFormatError(path, None, f'axes map needs three entries, got {list(axes_map)}')
    out = np.empty_like(xyz)
    for k, entry in enumerate(axes_map):
        sign = -1.0 if entry.startswith('-') else 1.0
        name = entry.lstrip('+-')
        if name not in 'xyz' or len(name) != 1:
            raise TraceFormatError(path, None, f'axes map entry {entry!r}: expected x, y or z '
                                   'with an optional sign')
        out[:, k] = sign * xyz[:, 'xyz'.index(name)]
    return out


def _data_lines(path: Path) -> list[tuple[int, str]]:
    try:
        text = path.read_text(encoding='utf-8')
    except UnicodeDecodeError as err:
        raise TraceFormatError(path, None, f'not a text file ({err.reason})') from None
    return [(k, s.strip()) for k, s in enumerate(text.splitlines(), start=1) if s.strip()]


def _read_kim(path: Path) -> tuple[np.ndarray, np.ndarray]:
    rows = _data_lines(path)
    if not rows:
        raise TraceFormatError(path, None, 'empty file')
    if rows[0][1].lower() == 'trajectory':
        values, lines = [], []
        for line, text in rows[1:]:
            tokens = text.split()
            if len(tokens) != 3:
                raise TraceFormatError(path, line, f'expected 3 columns, got {len(tokens)}')
            values.append([_number(tok, path, line, f'column {c + 1}')
                           for c, tok in enumerate(tokens)])
            lines.append(line)
        xyz = np.array(values, dtype=float).reshape(-1, 3) * 1e-3
        xyz[:, 0] = -xyz[:, 0]
        return np.arange(len(values)) * HEXA_SAMPLE_S, xyz
    times, values, lines = [], [], []
    for line, text in rows:
        tokens = text.split()
        if len(tokens) not in (4, 7):
            raise TraceFormatError(path, line, f'expected 7 columns (time_s x y z rx ry rz in '
                                   f'mm and deg), got {len(tokens)}')
        numbers = [_number(tok, path, line, f'column {c + 1}') for c, tok in enumerate(tokens)]
        times.append(numbers[0])
        values.append(numbers[1:4])
        lines.append(line)
    if len(times) > 1 and all(v == 0.0 for v in [times[-1], *values[-1]]):
        raise TraceFormatError(path, lines[-1], 'an all-zero terminator row is not part of '
                               'this format')
    _check_time(times, lines, path)
    return np.array(times), np.array(values) * 1e-3


def _read_extmarker(path: Path) -> tuple[np.ndarray, np.ndarray]:
    rows = _data_lines(path)
    if not rows:
        raise TraceFormatError(path, None, 'empty file')
    header = [h.strip().strip('"').lower() for h in rows[0][1].split(';')]
    if header[:1] != ['frame'] or not {'x', 'y', 'z'} <= set(header):
        raise TraceFormatError(path, rows[0][0], 'expected the header "Frame";"Timestamp";'
                               f'"x";"y";"z", got {rows[0][1]!r}')
    columns = [header.index(c) for c in ('frame', 'x', 'y', 'z')]
    frames, values, lines = [], [], []
    for line, text in rows[1:]:
        tokens = [t.strip() for t in text.split(';')]
        if len(tokens) != len(header):
            raise TraceFormatError(path, line, f'expected {len(header)} fields separated by '
                                   f'";", got {len(tokens)}')
        numbers = []
        for name, c in zip(('Frame', 'x', 'y', 'z'), columns):
            token = tokens[c]
            if '.' in token and ',' not in token and name != 'Frame':
                raise TraceFormatError(path, line, f'{name} uses a decimal point ({token!r}); '
                                       'this format uses a decimal comma')
            numbers.append(_number(token.replace(',', '.'), path, line, name))
        frames.append(numbers[0])
        values.append(numbers[1:])
        lines.append(line)
    if frames and all(v == 0.0 for v in [frames[-1], *values[-1]]):
        frames, values, lines = frames[:-1], values[:-1], lines[:-1]  # the documented terminator
    for k, (f, v) in enumerate(zip(frames, values)):
        if k > 0 and f == 0.0 and all(x == 0.0 for x in v):
            raise TraceFormatError(path, lines[k], 'all-zero terminator row before the end')
    times = [f / EXTMARKER_FRAME_RATE_HZ for f in frames]
    _check_time(times, lines, path)
    xyz = np.array(values, dtype=float).reshape(-1, 3) * 1e-3
    return np.array(times), xyz - xyz[:1]


def _read_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    rows = _data_lines(path)
    if not rows:
        raise TraceFormatError(path, None, 'empty file')
    header = [h.strip() for h in rows[0][1].split(',')]
    if header == ['time_s', 'x_m', 'y_m', 'z_m']:
        scale = 1.0
    elif header == ['time_s', 'x_mm', 'y_mm', 'z_mm']:
        scale = 1e-3
    else:
        raise TraceFormatError(path, rows[0][0], 'expected the header time_s,x_m,y_m,z_m '
                               f'(or time_s,x_mm,y_mm,z_mm), got {rows[0][1]!r}')
    times, values, lines = [], [], []
    for line, text in rows[1:]:
        tokens = [t.strip() for t in text.split(',')]
        if len(tokens) != 4:
            hint = ' (a decimal comma?)' if len(tokens) > 4 else ''
            raise TraceFormatError(path, line, f'expected 4 comma-separated fields, got '
                                   f'{len(tokens)}{hint}')
        numbers = [_number(tok, path, line, header[c]) for c, tok in enumerate(tokens)]
        times.append(numbers[0])
        values.append(numbers[1:])
        lines.append(line)
    _check_time(times, lines, path)
    return np.array(times), np.array(values, dtype=float).reshape(-1, 3) * scale


def load_trace(path: str | Path, fmt: TraceFormat,
               axes_map: Sequence[str] = DEFAULT_AXES_MAP) -> Trace:
    """Read a trace file of format ``fmt``; times start at 0."""
    path = Path(path)
    if fmt not in FORMATS:
        raise TraceFormatError(path, None, f'unknown format {fmt!r}; known: {", ".join(FORMATS)}')
    if not path.is_file():
        raise TraceFormatError(path, None, 'no such file')
    reader = {'kim': _read_kim, 'extmarker': _read_extmarker, 'csv': _read_csv}[fmt]
    t_s, xyz = reader(path)
    if t_s.size < 2:
        raise TraceFormatError(path, None, f'{t_s.size} samples; at least two are needed')
    return Trace(path.stem, t_s - t_s[0], _apply_axes_map(xyz, axes_map, path))


def load_trace_bag(path: str | Path, topic: str = '/patient/tumor_position') -> Trace:
    """Read a trace from the PointStamped messages of ``topic`` in a rosbag2 bag.

    Sample times are the messages' header stamps (the time each position was true).
    """
    from rosbags.highlevel import AnyReader  # a dependency of the bag tools only
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY))
        reader.open()
    except Exception as err:  # noqa: BLE001 - rosbags raises several unrelated types
        raise TraceFormatError(path, None, f'cannot open the bag: {err}') from None
    try:
        connections = [c for c in reader.connections if c.topic == topic]
        if not connections:
            topics = sorted({c.topic for c in reader.connections})
            raise TraceFormatError(path, None, f'no topic {topic} in the bag (it has {topics})')
        wrong = [c.msgtype for c in connections if c.msgtype != 'geometry_msgs/msg/PointStamped']
        if wrong:
            raise TraceFormatError(path, None, f'{topic} is {wrong[0]}, not PointStamped')
        times, values = [], []
        for conn, _, raw in reader.messages(connections=connections):
            # A PointStamped (checked above) of a class rosbags builds at run time.
            msg: Any = reader.deserialize(raw, conn.msgtype)
            times.append(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
            values.append([msg.point.x, msg.point.y, msg.point.z])
    finally:
        reader.close()
    order = np.argsort(times, kind='stable')
    t_s = np.asarray(times)[order]
    if t_s.size < 2:
        raise TraceFormatError(path, None, f'{t_s.size} messages on {topic}; at least two '
                               'are needed')
    if np.any(np.diff(t_s) <= 0.0):
        raise TraceFormatError(path, None, f'repeated header stamps on {topic}')
    return Trace(path.name, t_s - t_s[0], np.asarray(values, dtype=float)[order])
