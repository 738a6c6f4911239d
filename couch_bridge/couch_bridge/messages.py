"""Messages of the couch serial protocol (``couch_bridge/PROTOCOL.md``): payloads ↔ values.

Positions travel as int32 µm (prismatic) or µrad (revolute): exact to 1 µ, within ±2147 m /
±2147 rad, far beyond any couch. Every encoder checks each value against its field before it
packs (NaN, infinities, values beyond an int32 of µ units, counts beyond a byte, rates,
sequence numbers) and raises :class:`EncodeError` naming the field, the value and the allowed
range; every decoder raises :class:`PayloadError` for bytes that do not decode. Nothing else
escapes them (no ``struct.error``, no ``OverflowError``). Pure code.
"""

from __future__ import annotations

import enum
import math
import operator
import reprlib
import struct
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from couch_bridge.errors import EncodeError, PayloadError
from couch_bridge.framing import MAX_PAYLOAD

PROTOCOL_VERSION = 1
MICRO = 1e6
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
#: The smallest and largest value an int32 of µ units carries, in m or rad (m/s, rad/s).
MICRO_MIN, MICRO_MAX = INT32_MIN / MICRO, INT32_MAX / MICRO
#: STATUS_RATE's range, status frames per second.
STATUS_RATE_MIN_HZ, STATUS_RATE_MAX_HZ = 1, 1000
#: Longest NACK reason text, bytes of UTF-8 (longer texts are cut at a character boundary).
NACK_TEXT_BYTES = 400
_STATUS_HEAD = struct.Struct('<QBHB')  # device time, state, faults, joint count
#: Most joints a SETPOINT carries: a uint8 count and 4 bytes a joint in a frame's payload.
SETPOINT_MAX_JOINTS = min(0xFF, (MAX_PAYLOAD - 1) // 4)
#: Most joints a STATUS carries: positions and velocities, 8 bytes a joint, after the head
#: and the table-top pose.
STATUS_MAX_JOINTS = min(0xFF, (MAX_PAYLOAD - _STATUS_HEAD.size - 24) // 8)
#: Longest HELLO_ACK identity, bytes of UTF-8.
IDENTITY_BYTES = MAX_PAYLOAD - 4


class T(enum.IntEnum):
    """Message types."""

    HELLO = 0x01
    SETPOINT = 0x02
    ENABLE = 0x03
    STOP = 0x04
    ESTOP = 0x05
    RESET = 0x06
    HEARTBEAT = 0x07
    STATUS_RATE = 0x08
    POSE = 0x09
    HELLO_ACK = 0x81
    ACK = 0x90
    NACK = 0x91
    STATUS = 0xA0
    DEVICE_HEARTBEAT = 0xA1


COMMANDS = {T.HELLO, T.SETPOINT, T.ENABLE, T.STOP, T.ESTOP, T.RESET, T.HEARTBEAT, T.STATUS_RATE,
            T.POSE}


class DeviceState(enum.IntEnum):
    DISABLED = 0
    ENABLED = 1
    STOPPED = 2
    ESTOPPED = 3
    FAULT = 4


class Nack(enum.IntEnum):
    UNKNOWN_TYPE = 1
    BAD_PAYLOAD = 2
    NOT_ALLOWED = 3
    OUT_OF_LIMITS = 4
    UNSUPPORTED_VERSION = 5


FAULT_HEARTBEAT = 1 << 0
FAULT_LIMITS = 1 << 1
FAULT_DRIVE = 1 << 2
FAULT_NAMES = {FAULT_HEARTBEAT: 'host heartbeat lost', FAULT_LIMITS: 'setpoint out of limits',
               FAULT_DRIVE: 'drive fault'}


def fault_names(faults: int) -> list[str]:
    """The fault bits set in ``faults``, in words (unknown bits as ``bit N``)."""
    return [FAULT_NAMES.get(1 << k, f'bit {k}') for k in range(16) if faults & (1 << k)]


@dataclass(frozen=True)
class _Quantity:
    """What a field of int32 µ units holds: its name in errors and its SI and wire units."""

    name: str
    unit: str
    wire: str


POSITION = _Quantity('position', 'm or rad', 'µm or µrad')
VELOCITY = _Quantity('velocity', 'm/s or rad/s', 'µm/s or µrad/s')
TRANSLATION = _Quantity('translation', 'm', 'µm')
ROTATION = _Quantity('rotation vector', 'rad', 'µrad')


def check_uint(value: object, bits: int, field: str) -> int:
    """Return ``value`` as an int that fits an unsigned field of ``bits`` bits.

    Raises:
        EncodeError: not an integer, or outside 0..2**bits - 1.
    """
    largest = (1 << bits) - 1
    try:
        number = operator.index(value)  # type: ignore[arg-type]  # any object: TypeError is the refusal
    except TypeError as err:
        msg = f'{field} = {value!r} is not an integer (allowed 0..{largest}, uint{bits})'
        raise EncodeError(msg) from err
    if not 0 <= number <= largest:
        msg = f'{field} = {number} is outside 0..{largest} (uint{bits})'
        raise EncodeError(msg)
    return number


def _vector(values: npt.ArrayLike, field: str, length: int | None = None) -> np.ndarray:
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as err:
        msg = f'{field}: expected numbers, got {reprlib.repr(values)} ({err})'
        raise EncodeError(msg) from err
    if array.ndim != 1:
        msg = f'{field}: expected a 1-D sequence of numbers, got shape {array.shape}'
        raise EncodeError(msg)
    if length is not None and array.size != length:
        msg = f'{field}: expected {length} values, got {array.size}'
        raise EncodeError(msg)
    return array


def to_micro(values: npt.ArrayLike, field: str = 'value', quantity: _Quantity = POSITION,
             length: int | None = None) -> list[int]:
    """``values`` (SI) as int32 µ units, rounded to the nearest (half to even).

    Args:
        values: shape (n,), in ``quantity.unit``; ``length``, if given, is the required n.
        field: the field's name in errors (``SETPOINT``, ``POSE``).
        quantity: what the values are (for the error's name and units).

    Raises:
        EncodeError: a value that is NaN, infinite or outside ``MICRO_MIN``..``MICRO_MAX``
            (after rounding), or an array of another shape; the message names the field,
            the index, the value and the allowed range.
    """
    array = _vector(values, f'{field} {quantity.name}', length)
    with np.errstate(over='ignore', invalid='ignore'):
        micro = np.rint(array * MICRO)
    bad = ~((micro >= INT32_MIN) & (micro <= INT32_MAX))  # NaN compares False: bad
    if bad.any():
        index = int(np.flatnonzero(bad)[0])
        value = float(array[index])
        what = 'is not a finite number' if not math.isfinite(value) else \
            f'is outside the range of an int32 in {quantity.wire}'
        msg = (f'{field} {quantity.name}[{index}] = {value!r} {quantity.unit} {what}: allowed '
               f'{MICRO_MIN!r} to {MICRO_MAX!r} {quantity.unit}')
        raise EncodeError(msg)
    return [int(v) for v in micro]


def joints_payload(positions: npt.ArrayLike) -> bytes:
    """SETPOINT payload: the joint count and each position in int32 µm or µrad.

    Raises:
        EncodeError: more than ``SETPOINT_MAX_JOINTS`` joints, or a position that
            :func:`to_micro` refuses.
    """
    q = _vector(positions, 'SETPOINT positions')
    if q.size > SETPOINT_MAX_JOINTS:
        msg = (f'SETPOINT of {q.size} joints: at most {SETPOINT_MAX_JOINTS} fit a frame '
               f'(a uint8 count, then 4 bytes a joint, in at most {MAX_PAYLOAD} bytes)')
        raise EncodeError(msg)
    micro = to_micro(q, 'SETPOINT', POSITION)
    return struct.pack(f'<B{len(micro)}i', len(micro), *micro)


def pose_payload(translation_m: npt.ArrayLike, rotvec_rad: npt.ArrayLike) -> bytes:
    """POSE payload: 3 × int32 translation µm, 3 × int32 rotation vector µrad.

    Raises:
        EncodeError: not 3 values each, or a value that :func:`to_micro` refuses.
    """
    return struct.pack('<6i', *to_micro(translation_m, 'POSE', TRANSLATION, 3),
                       *to_micro(rotvec_rad, 'POSE', ROTATION, 3))


def pose_from(payload: bytes) -> tuple[np.ndarray, np.ndarray]:
    if len(payload) != 24:
        raise PayloadError(f'POSE needs 24 bytes, got {len(payload)}')
    values = np.array(struct.unpack('<6i', payload), dtype=float) / MICRO
    return values[:3], values[3:]


def joints_from(payload: bytes) -> np.ndarray:
    if len(payload) < 1:
        raise PayloadError('empty setpoint')
    n = payload[0]
    if len(payload) != 1 + 4 * n:
        raise PayloadError(f'setpoint of {n} joints needs {1 + 4 * n} bytes, got {len(payload)}')
    return np.array(struct.unpack_from(f'<{n}i', payload, 1), dtype=float) / MICRO


def status_rate_payload(rate_hz: int) -> bytes:
    """STATUS_RATE payload: uint16 status frames per second.

    Raises:
        EncodeError: not an integer within ``STATUS_RATE_MIN_HZ``..``STATUS_RATE_MAX_HZ``.
    """
    try:
        rate = operator.index(rate_hz)
    except TypeError as err:
        msg = (f'STATUS_RATE rate = {rate_hz!r} is not an integer (allowed '
               f'{STATUS_RATE_MIN_HZ}..{STATUS_RATE_MAX_HZ} Hz)')
        raise EncodeError(msg) from err
    if not STATUS_RATE_MIN_HZ <= rate <= STATUS_RATE_MAX_HZ:
        msg = (f'STATUS_RATE rate = {rate} Hz is outside {STATUS_RATE_MIN_HZ}..'
               f'{STATUS_RATE_MAX_HZ} Hz')
        raise EncodeError(msg)
    return struct.pack('<H', rate)


def status_rate_from(payload: bytes) -> int:
    if len(payload) != 2:
        raise PayloadError(f'STATUS_RATE takes a uint16, got {len(payload)} bytes')
    (rate,) = struct.unpack('<H', payload)
    if not STATUS_RATE_MIN_HZ <= rate <= STATUS_RATE_MAX_HZ:
        raise PayloadError(f'status rate {rate} outside {STATUS_RATE_MIN_HZ}..{STATUS_RATE_MAX_HZ} Hz')
    return int(rate)


@dataclass(frozen=True)
class HelloAck:
    version: int
    joints: int
    status_rate_hz: int
    identity: str  # model;device id;firmware

    def pack(self) -> bytes:
        """Raises: EncodeError: a field that does not fit (uint8, uint8, uint16, at most
        ``IDENTITY_BYTES`` of UTF-8)."""
        head = struct.pack('<BBH', check_uint(self.version, 8, 'HELLO_ACK version'),
                           check_uint(self.joints, 8, 'HELLO_ACK joint count'),
                           check_uint(self.status_rate_hz, 16, 'HELLO_ACK status rate (Hz)'))
        try:
            identity = self.identity.encode()
        except (AttributeError, UnicodeEncodeError) as err:
            msg = f'HELLO_ACK identity {self.identity!r} is not UTF-8 text ({err})'
            raise EncodeError(msg) from err
        if len(identity) > IDENTITY_BYTES:
            msg = (f'HELLO_ACK identity of {len(identity)} bytes: at most {IDENTITY_BYTES} '
                   f'fit a frame')
            raise EncodeError(msg)
        return head + identity

    @classmethod
    def unpack(cls, payload: bytes) -> HelloAck:
        if len(payload) < 4:
            raise PayloadError('short HELLO_ACK')
        version, joints, rate = struct.unpack_from('<BBH', payload)
        return cls(version, joints, rate, bytes(payload[4:]).decode(errors='replace'))

    @property
    def model(self) -> str:
        return self.identity.split(';')[0]

    @property
    def device_id(self) -> str:
        """The device's own id (its serial number), '' when the identity names none."""
        parts = self.identity.split(';')
        return parts[1] if len(parts) > 1 else ''


@dataclass(frozen=True)
class Status:
    time_us: int
    state: DeviceState
    faults: int
    positions: np.ndarray  # m or rad
    velocities: np.ndarray  # m/s or rad/s
    translation_m: np.ndarray
    rotvec_rad: np.ndarray

    def pack(self) -> bytes:
        """Raises: EncodeError: a field that does not fit (time uint64, faults uint16, a
        state that is not a :class:`DeviceState`, more than ``STATUS_MAX_JOINTS`` joints,
        positions and velocities of different lengths, a value :func:`to_micro` refuses)."""
        time_us = check_uint(self.time_us, 64, 'STATUS device time (µs)')
        faults = check_uint(self.faults, 16, 'STATUS fault bits')
        try:
            state = DeviceState(self.state)
        except ValueError as err:
            msg = f'STATUS state = {self.state!r} is not a device state (0..{int(max(DeviceState))})'
            raise EncodeError(msg) from err
        positions = _vector(self.positions, 'STATUS positions')
        velocities = _vector(self.velocities, 'STATUS velocities')
        n = positions.size
        if velocities.size != n:
            msg = f'STATUS: {n} positions but {velocities.size} velocities'
            raise EncodeError(msg)
        if n > STATUS_MAX_JOINTS:
            msg = (f'STATUS of {n} joints: at most {STATUS_MAX_JOINTS} fit a frame (8 bytes '
                   f'a joint after {_STATUS_HEAD.size + 24} bytes, in at most {MAX_PAYLOAD})')
            raise EncodeError(msg)
        values = [*to_micro(positions, 'STATUS', POSITION),
                  *to_micro(velocities, 'STATUS', VELOCITY),
                  *to_micro(self.translation_m, 'STATUS', TRANSLATION, 3),
                  *to_micro(self.rotvec_rad, 'STATUS', ROTATION, 3)]
        return _STATUS_HEAD.pack(time_us, int(state), faults, n) + \
            struct.pack(f'<{len(values)}i', *values)

    @classmethod
    def unpack(cls, payload: bytes) -> Status:
        head = _STATUS_HEAD
        if len(payload) < head.size:
            raise PayloadError('short STATUS')
        time_us, state, faults, n = head.unpack_from(payload)
        expected = head.size + 4 * (2 * n + 6)
        if len(payload) != expected:
            raise PayloadError(f'STATUS of {n} joints needs {expected} bytes, got {len(payload)}')
        values = np.array(struct.unpack_from(f'<{2 * n + 6}i', payload, head.size), float) / MICRO
        try:
            device_state = DeviceState(state)
        except ValueError as err:
            raise PayloadError(f'unknown device state {state}') from err
        return cls(time_us, device_state, faults, values[:n], values[n:2 * n],
                   values[2 * n:2 * n + 3], values[2 * n + 3:])


def ack(seq: int) -> bytes:
    """ACK payload. Raises: EncodeError: ``seq`` outside 0..65535."""
    return struct.pack('<H', check_uint(seq, 16, 'ACK sequence number'))


def nack(seq: int, reason: Nack, text: str) -> bytes:
    """NACK payload; ``text`` goes as UTF-8 (unencodable characters as ``?``), cut at a
    character boundary to at most ``NACK_TEXT_BYTES``.

    Raises:
        EncodeError: ``seq`` outside 0..65535, or ``reason`` not a :class:`Nack`.
    """
    number = check_uint(seq, 16, 'NACK sequence number')
    try:
        code = Nack(reason)
    except ValueError as err:
        msg = f'NACK reason = {reason!r} is not a NACK reason code (1..{int(max(Nack))})'
        raise EncodeError(msg) from err
    data = str(text).encode(errors='replace')[:NACK_TEXT_BYTES]
    return struct.pack('<HB', number, int(code)) + data.decode(errors='ignore').encode()


def unpack_nack(payload: bytes) -> tuple[int, Nack, str]:
    if len(payload) < 3:
        raise PayloadError('short NACK')
    seq, reason = struct.unpack_from('<HB', payload)
    try:
        code = Nack(reason)
    except ValueError as err:
        raise PayloadError(f'unknown NACK reason {reason}') from err
    return seq, code, bytes(payload[3:]).decode(errors='replace')
