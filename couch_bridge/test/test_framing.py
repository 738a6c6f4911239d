"""Framing properties (Hypothesis): round trips, corruption detected, resynchronization."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from couch_bridge.framing import MAX_PAYLOAD, SYNC, Decoder, Frame, FrameError, crc16, encode

frames = st.builds(Frame, st.integers(0, 255), st.integers(0, 0xFFFF),
                   st.binary(max_size=MAX_PAYLOAD))


def test_crc_is_ccitt_false() -> None:
    assert crc16(b'123456789') == 0x29B1  # the check value of CRC-16/CCITT-FALSE


@given(st.lists(frames, min_size=1, max_size=8), st.data())
def test_any_frames_round_trip_in_any_chunking(items: list[Frame], data: st.DataObject) -> None:
    stream = b''.join(encode(f) for f in items)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=10)))
    decoder, out, last = Decoder(), [], 0
    for cut in [*cuts, len(stream)]:
        out += decoder.feed(stream[last:cut])
        last = cut
    assert out == items
    assert decoder.stats.bad_crc == 0 and decoder.pending == 0


@given(frames, st.data())
def test_up_to_three_flipped_bits_are_detected(frame: Frame, data: st.DataObject) -> None:
    raw = bytearray(encode(frame))
    bits = data.draw(st.lists(st.integers(16, 8 * len(raw) - 1), min_size=1, max_size=3,
                              unique=True))  # anywhere after the sync
    for b in bits:
        raw[b // 8] ^= 1 << (b % 8)
    decoder = Decoder()
    got = decoder.feed(bytes(raw)) + decoder.feed(b'\x00' * (MAX_PAYLOAD + 16))
    assert got == []  # nothing corrupted is ever delivered
    assert decoder.stats.bad_crc + decoder.stats.bad_header >= 1


@given(frames, st.integers(16, 10_000), st.integers(1, 0xFFFF))
def test_any_burst_of_up_to_16_bits_is_detected(frame: Frame, at: int, pattern: int) -> None:
    raw = bytearray(encode(frame))
    at = 16 + at % (8 * len(raw) - 16 - 15)
    value = int.from_bytes(raw, 'big') ^ (pattern << (8 * len(raw) - at - 16))
    corrupted = value.to_bytes(len(raw), 'big')
    decoder = Decoder()
    got = decoder.feed(corrupted) + decoder.feed(b'\x00' * (MAX_PAYLOAD + 16))
    assert got == []


@settings(max_examples=200)
@given(st.lists(st.tuples(st.binary(max_size=64), frames), min_size=1, max_size=6), frames)
def test_decoder_resynchronizes_after_arbitrary_garbage(pairs, tail: Frame) -> None:
    stream = b''.join(g + encode(f) for g, f in pairs) + encode(tail)
    got = Decoder().feed(stream)
    # Garbage may by chance contain a frame that checks (probability ~2^-16 per candidate),
    # but every real frame is recovered, in order, and the tail too.
    real = [f for _, f in pairs] + [tail]
    it = iter(got)
    assert all(any(g == f for g in it) for f in real)


def test_sync_inside_a_payload_and_a_lying_length() -> None:
    a = Frame(2, 7, SYNC + b'\x01\x02\xff\x01' + b'x' * 20)
    b = Frame(3, 8, b'ok')
    broken = bytearray(encode(a))
    broken[6] = 0xF0  # length now 496: a lie the CRC exposes once enough bytes arrive
    decoder = Decoder()
    got = decoder.feed(bytes(broken) + encode(b) + b'\x00' * 600)
    assert got == [b]
    assert decoder.stats.bad_crc >= 1


def test_encode_refuses_what_does_not_fit() -> None:
    with pytest.raises(FrameError, match='payload'):
        encode(Frame(1, 1, b'x' * (MAX_PAYLOAD + 1)))
    with pytest.raises(FrameError, match='sequence'):
        encode(Frame(1, 70000))
