"""Messages of the couch serial protocol (``couch_bridge/PROTOCOL.md``): payloads ↔ values.

Positions travel as int32 µm (prismatic) or µrad (revolute): exact, and ±2147 m / ±2147 rad
is far beyond any couch. Pure code.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

import numpy as np

PROTOCOL_VERSION = 1
MICRO = 1e6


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


class PayloadError(ValueError):
    """A payload that does not decode."""


def to_micro(values: np.ndarray) -> list[int]:
    return [int(round(float(v) * MICRO)) for v in values]


def joints_payload(positions: np.ndarray) -> bytes:
    q = to_micro(positions)
    return struct.pack(f'<B{len(q)}i', len(q), *q)


def pose_payload(translation_m: np.ndarray, rotvec_rad: np.ndarray) -> bytes:
    return struct.pack('<6i', *to_micro(translation_m), *to_micro(rotvec_rad))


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


@dataclass(frozen=True)
class HelloAck:
    version: int
    joints: int
    status_rate_hz: int
    identity: str  # model;device id;firmware

    def pack(self) -> bytes:
        return struct.pack('<BBH', self.version, self.joints, self.status_rate_hz) + \
            self.identity.encode()

    @classmethod
    def unpack(cls, payload: bytes) -> HelloAck:
        if len(payload) < 4:
            raise PayloadError('short HELLO_ACK')
        version, joints, rate = struct.unpack_from('<BBH', payload)
        return cls(version, joints, rate, payload[4:].decode(errors='replace'))

    @property
    def model(self) -> str:
        return self.identity.split(';')[0]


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
        n = len(self.positions)
        return struct.pack(f'<QBHB{n}i{n}i3i3i', self.time_us, int(self.state), self.faults, n,
                           *to_micro(self.positions), *to_micro(self.velocities),
                           *to_micro(self.translation_m), *to_micro(self.rotvec_rad))

    @classmethod
    def unpack(cls, payload: bytes) -> Status:
        head = struct.Struct('<QBHB')
        if len(payload) < head.size:
            raise PayloadError('short STATUS')
        time_us, state, faults, n = head.unpack_from(payload)
        expected = head.size + 4 * (2 * n + 6)
        if len(payload) != expected:
            raise PayloadError(f'STATUS of {n} joints needs {expected} bytes, got {len(payload)}')
        values = np.array(struct.unpack_from(f'<{2 * n + 6}i', payload, head.size), float) / MICRO
        try:
            device_state = DeviceState(state)
        except ValueError:
            raise PayloadError(f'unknown device state {state}') from None
        return cls(time_us, device_state, faults, values[:n], values[n:2 * n],
                   values[2 * n:2 * n + 3], values[2 * n + 3:])


def ack(seq: int) -> bytes:
    return struct.pack('<H', seq)


def nack(seq: int, reason: Nack, text: str) -> bytes:
    return struct.pack('<HB', seq, int(reason)) + text.encode()[:400]


def unpack_nack(payload: bytes) -> tuple[int, Nack, str]:
    if len(payload) < 3:
        raise PayloadError('short NACK')
    seq, reason = struct.unpack_from('<HB', payload)
    return seq, Nack(reason), payload[3:].decode(errors='replace')
