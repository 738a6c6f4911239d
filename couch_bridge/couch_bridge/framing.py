"""Framing of the couch serial protocol (see ``couch_bridge/PROTOCOL.md``): bytes in, frames out.

Pure code, no I/O: :func:`encode` builds a frame; :class:`Decoder` takes bytes as they come
(any chunking) and returns the frames that check, resynchronizing after garbage, dropped
bytes and corrupted frames, and counting what it dropped.
"""

from __future__ import annotations

import binascii
import operator
import struct
from dataclasses import dataclass

from couch_bridge.errors import FrameError

SYNC = b'\xa5\x5a'
VERSION = 1
MAX_PAYLOAD = 512
HEADER = struct.Struct('<BBHH')  # version, type, sequence, length
HEADER_BYTES = len(SYNC) + HEADER.size
CRC_BYTES = 2
#: How many of the sequence numbers it executed last a device remembers (PROTOCOL.md,
#: *Sequence numbers*): a repeat among them is acknowledged again, not executed.
REMEMBERED_SEQS = 64
#: How far ahead of its oldest unanswered command a host may send, in sequence numbers:
#: half of what the device remembers, so that a retry always reaches a device that still
#: remembers whether it executed it.
SEND_WINDOW = REMEMBERED_SEQS // 2


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (binascii implements it: polynomial 0x1021, initial 0xFFFF)."""
    return binascii.crc_hqx(data, 0xFFFF)


@dataclass(frozen=True)
class Frame:
    type: int
    seq: int
    payload: bytes = b''


def _header_field(value: object, what: str, largest: int) -> int:
    try:
        number = operator.index(value)  # type: ignore[arg-type]  # any object: TypeError is the refusal
    except TypeError as err:
        msg = f'{what} {value!r} is not an integer (0..{largest})'
        raise FrameError(msg) from err
    if not 0 <= number <= largest:
        msg = f'{what} {number} outside 0..{largest}'
        raise FrameError(msg)
    return number


def encode(frame: Frame) -> bytes:
    """The bytes of ``frame`` on the line.

    Raises:
        FrameError: a type outside 0..255, a sequence number outside 0..65535, a payload
            that is not bytes or is longer than ``MAX_PAYLOAD``.
    """
    ftype = _header_field(frame.type, 'frame type', 0xFF)
    seq = _header_field(frame.seq, 'sequence number', 0xFFFF)
    if not isinstance(frame.payload, bytes | bytearray | memoryview):
        msg = f'payload must be bytes, got {type(frame.payload).__name__}'
        raise FrameError(msg)
    payload = bytes(frame.payload)
    if len(payload) > MAX_PAYLOAD:
        msg = f'payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}'
        raise FrameError(msg)
    body = HEADER.pack(VERSION, ftype, seq, len(payload)) + payload
    return SYNC + body + struct.pack('<H', crc16(body))


@dataclass
class DecoderStats:
    frames: int = 0
    bad_crc: int = 0
    bad_header: int = 0
    skipped_bytes: int = 0  # bytes discarded while looking for a frame


class Decoder:
    """Incremental decoder; ``feed(data)`` returns the complete, checked frames."""

    def __init__(self) -> None:
        self._buffer = bytearray()
        self.stats = DecoderStats()

    def feed(self, data: bytes) -> list[Frame]:
        self._buffer += data
        frames: list[Frame] = []
        buf = self._buffer
        while True:
            start = buf.find(SYNC)
            if start < 0:
                # Keep a last byte that may be the first half of a sync.
                keep = 1 if buf[-1:] == SYNC[:1] else 0
                self.stats.skipped_bytes += len(buf) - keep
                del buf[:len(buf) - keep]
                break
            if start:
                self.stats.skipped_bytes += start
                del buf[:start]
            if len(buf) < HEADER_BYTES:
                break
            version, ftype, seq, length = HEADER.unpack_from(buf, len(SYNC))
            if version != VERSION or length > MAX_PAYLOAD:
                self.stats.bad_header += 1
                self.stats.skipped_bytes += 1
                del buf[:1]  # resume one byte after the rejected sync
                continue
            total = HEADER_BYTES + length + CRC_BYTES
            if len(buf) < total:
                break
            body = bytes(buf[len(SYNC):HEADER_BYTES + length])
            (crc,) = struct.unpack_from('<H', buf, HEADER_BYTES + length)
            if crc != crc16(body):
                self.stats.bad_crc += 1
                self.stats.skipped_bytes += 1
                del buf[:1]
                continue
            frames.append(Frame(ftype, seq, body[HEADER.size:]))
            self.stats.frames += 1
            del buf[:total]
        return frames

    @property
    def pending(self) -> int:
        """Bytes held waiting for the rest of a frame."""
        return len(self._buffer)
