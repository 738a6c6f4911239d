"""Every encoder and decoder of the protocol (Hypothesis): a round trip to the µ, or its own
error naming the field, never ``struct.error``, ``OverflowError`` or anything else.

The floats are anything a float64 can be (NaN, ±inf, subnormals, ±1e308) and values around
the edges of an int32 of µ units (±2147.483647 m); the lengths run past what a byte and a
frame hold.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from couch_bridge.errors import (
    BridgeError,
    EncodeError,
    FrameError,
    PayloadError,
    ProtocolError,
    SettingError,
)
from couch_bridge.framing import MAX_PAYLOAD, Decoder, Frame, encode
from couch_bridge.messages import (
    IDENTITY_BYTES,
    INT32_MAX,
    INT32_MIN,
    MICRO,
    MICRO_MAX,
    MICRO_MIN,
    NACK_TEXT_BYTES,
    SETPOINT_MAX_JOINTS,
    STATUS_MAX_JOINTS,
    DeviceState,
    HelloAck,
    Nack,
    Status,
    ack,
    fault_names,
    joints_from,
    joints_payload,
    nack,
    pose_from,
    pose_payload,
    status_rate_from,
    status_rate_payload,
    to_micro,
    unpack_nack,
)

#: Examples per property (Hypothesis' default is 100).
EXAMPLES = 400
PROPERTY = settings(max_examples=EXAMPLES, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
#: Half a µ, and the float64 error of a value near 2147 (m or rad) divided by 1e6.
HALF_MICRO = 0.5 / MICRO + 1e-12

EDGES = [MICRO_MAX, MICRO_MIN, MICRO_MAX + 0.5e-6, MICRO_MIN - 0.5e-6, 2147.4836475,
         -2147.4836485, 2147.48364749, 2148.0, -2148.0, 3000.0, 1e6, -1e6, 1e308, -1e308,
         5e-324, -5e-324, 2.2250738585072014e-308, 1e-7, 0.5e-6, 1.5e-6, -0.0, 0.0,
         math.nan, math.inf, -math.inf]
FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True),
    st.floats(min_value=-2200.0, max_value=2200.0),
    st.floats(min_value=-0.01, max_value=0.01),
    st.sampled_from(EDGES),
)
#: Values that fit (mostly: the edges are the oracle's to judge).
FITTING = st.one_of(st.floats(MICRO_MIN, MICRO_MAX), st.floats(-0.01, 0.01))
#: Short vectors of anything, of values that fit, and long ones (past a byte and a frame).
VECTORS = st.one_of(st.lists(FLOATS, max_size=8), st.lists(FITTING, max_size=8),
                    st.lists(st.floats(-1.0, 1.0), min_size=50, max_size=300))
UTF8_TEXT = st.text(max_size=700)


def triples() -> st.SearchStrategy[list[float]]:
    """Three values (of anything, or fitting) most of the time, other lengths too."""
    return st.one_of(st.lists(FLOATS, min_size=3, max_size=3),
                     st.lists(FITTING, min_size=3, max_size=3), st.lists(FLOATS, max_size=5))


def micro(value: float) -> int | None:
    """The int32 µ value of ``value`` (Python's round, half to even), None if it has none."""
    scaled = value * MICRO
    if not math.isfinite(scaled):
        return None
    q = round(scaled)
    return q if INT32_MIN <= q <= INT32_MAX else None


def first_bad(values: list[float]) -> int | None:
    return next((i for i, v in enumerate(values) if micro(v) is None), None)


def assert_micro_round_trip(back: np.ndarray, sent: list[float]) -> None:
    assert back.tolist() == [micro(v) / MICRO for v in sent]  # type: ignore[operator]
    assert np.all(np.abs(back - np.array(sent, dtype=float)) <= HALF_MICRO)


# ---------------------------------------------------------------- encoders


@PROPERTY
@given(VECTORS)
def test_setpoint_round_trips_to_the_micro_or_names_what_does_not_fit(values: list[float]) -> None:
    bad = first_bad(values)
    event('setpoint: round trip' if len(values) <= SETPOINT_MAX_JOINTS and bad is None
          else 'setpoint: refused')
    if len(values) > SETPOINT_MAX_JOINTS:
        with pytest.raises(EncodeError, match=f'SETPOINT of {len(values)} joints: at most 127'):
            joints_payload(np.array(values))
        return
    if bad is not None:
        with pytest.raises(EncodeError, match=rf'SETPOINT position\[{bad}\] = .* allowed '
                                              r'-2147\.483648 to 2147\.483647 m or rad'):
            joints_payload(np.array(values))
        return
    payload = joints_payload(np.array(values))
    back = joints_from(payload)
    assert_micro_round_trip(back, values)
    assert joints_payload(back) == payload  # and back to the same bytes


@PROPERTY
@given(triples(), triples())
def test_pose_round_trips_to_the_micro_or_names_what_does_not_fit(
        translation: list[float], rotvec: list[float]) -> None:
    if len(translation) != 3:
        with pytest.raises(EncodeError, match=f'POSE translation: expected 3 values, got '
                                              f'{len(translation)}'):
            pose_payload(translation, rotvec)
        return
    if (bad := first_bad(translation)) is not None:
        with pytest.raises(EncodeError, match=rf'POSE translation\[{bad}\] .* m'):
            pose_payload(translation, rotvec)
        return
    if len(rotvec) != 3:
        with pytest.raises(EncodeError, match='POSE rotation vector: expected 3 values'):
            pose_payload(translation, rotvec)
        return
    if (bad := first_bad(rotvec)) is not None:
        with pytest.raises(EncodeError, match=rf'POSE rotation vector\[{bad}\] .* rad'):
            pose_payload(translation, rotvec)
        return
    event('pose: round trip')
    payload = pose_payload(translation, rotvec)
    t, r = pose_from(payload)
    assert_micro_round_trip(t, translation)
    assert_micro_round_trip(r, rotvec)
    assert pose_payload(t, r) == payload


STATES = st.one_of(st.sampled_from(list(DeviceState)), st.integers(-2, 8))  # 0..4 fit


JOINT_PAIRS = st.one_of(  # positions and velocities: as many of each, mostly
    st.integers(0, 70).flatmap(lambda n: st.tuples(*[st.lists(FITTING, min_size=n, max_size=n)] * 2)),
    st.tuples(st.lists(FLOATS, min_size=6, max_size=6), st.lists(FLOATS, min_size=6, max_size=6)),
    st.tuples(VECTORS, VECTORS))
THREE_FITTING = st.lists(FITTING, min_size=3, max_size=3)
#: (time, state, faults, (positions, velocities), translation, rotation vector): fields that
#: fit, and fields of anything.
STATUS_FIELDS = st.one_of(
    st.tuples(st.integers(0, 2**64 - 1), st.sampled_from(list(DeviceState)),
              st.integers(0, 0xFFFF),
              st.integers(0, STATUS_MAX_JOINTS).flatmap(
                  lambda n: st.tuples(*[st.lists(FITTING, min_size=n, max_size=n)] * 2)),
              THREE_FITTING, THREE_FITTING),
    st.tuples(st.integers(-2**65, 2**65), STATES, st.integers(-3, 2**17), JOINT_PAIRS, triples(),
              triples()))


@PROPERTY
@given(STATUS_FIELDS)
def test_status_round_trips_to_the_micro_or_refuses(
        fields: tuple[int, int, int, tuple[list[float], list[float]], list[float], list[float]]) -> None:
    time_us, state, faults, (positions, velocities), translation, rotvec = fields
    status = Status(time_us, state, faults, np.array(positions), np.array(velocities),  # type: ignore[arg-type]
                    np.array(translation), np.array(rotvec))
    fits = (0 <= time_us < 2**64 and 0 <= faults <= 0xFFFF and state in set(DeviceState)
            and len(positions) == len(velocities) <= STATUS_MAX_JOINTS
            and len(translation) == len(rotvec) == 3
            and all(first_bad(v) is None for v in (positions, velocities, translation, rotvec)))
    event('status: round trip' if fits else 'status: refused')
    if not fits:
        with pytest.raises(EncodeError, match='STATUS'):
            status.pack()
        return
    payload = status.pack()
    assert len(payload) <= MAX_PAYLOAD
    back = Status.unpack(payload)
    assert (back.time_us, back.state, back.faults) == (time_us, DeviceState(state), faults)
    for got, sent in ((back.positions, positions), (back.velocities, velocities),
                      (back.translation_m, translation), (back.rotvec_rad, rotvec)):
        assert_micro_round_trip(got, sent)
    assert back.pack() == payload


@PROPERTY
@given(st.integers(-3, 300), st.integers(-3, 300), st.integers(-3, 70_000), UTF8_TEXT)
def test_hello_ack_round_trips_or_refuses(version: int, joints: int, rate: int,
                                          identity: str) -> None:
    hello = HelloAck(version, joints, rate, identity)
    fits = (0 <= version <= 255 and 0 <= joints <= 255 and 0 <= rate <= 0xFFFF
            and len(identity.encode()) <= IDENTITY_BYTES)
    if not fits:
        with pytest.raises(EncodeError, match='HELLO_ACK'):
            hello.pack()
        return
    assert HelloAck.unpack(hello.pack()) == hello


def test_hello_ack_refuses_text_that_is_not_utf8() -> None:
    with pytest.raises(EncodeError, match='HELLO_ACK identity .* is not UTF-8'):
        HelloAck(1, 6, 100, 'hexapod;\ud800;fw').pack()  # a lone surrogate


@PROPERTY
@given(st.integers(-3, 70_000), st.one_of(st.sampled_from(list(Nack)), st.integers(-1, 9)),
       UTF8_TEXT)
def test_ack_and_nack_round_trip_or_refuse(seq: int, reason: int, text: str) -> None:
    if not 0 <= seq <= 0xFFFF:
        with pytest.raises(EncodeError, match=f'ACK sequence number = {seq} is outside 0..65535'):
            ack(seq)
        with pytest.raises(EncodeError, match='NACK sequence number'):
            nack(seq, Nack.BAD_PAYLOAD, text)
        return
    assert ack(seq) == seq.to_bytes(2, 'little')
    if reason not in set(Nack):
        with pytest.raises(EncodeError, match='NACK reason'):
            nack(seq, reason, text)  # type: ignore[arg-type]
        return
    payload = nack(seq, reason, text)  # type: ignore[arg-type]
    got_seq, got_reason, got_text = unpack_nack(payload)
    assert (got_seq, got_reason) == (seq, Nack(reason))
    assert len(got_text.encode()) <= NACK_TEXT_BYTES
    if len(text.encode()) <= NACK_TEXT_BYTES:
        assert got_text == text
    else:  # cut at a character boundary: a prefix, never a broken character
        assert text.startswith(got_text) and len(got_text.encode()) > NACK_TEXT_BYTES - 4


def test_nack_text_that_is_not_utf8_goes_as_question_marks() -> None:
    assert unpack_nack(nack(3, Nack.BAD_PAYLOAD, 'bad \ud800 byte'))[2] == 'bad ? byte'


@PROPERTY
@given(st.one_of(st.integers(-5, 70_000), st.floats(allow_nan=True), st.none(), st.text(max_size=3)))
def test_status_rate_round_trips_or_refuses(rate: object) -> None:
    if isinstance(rate, int) and 1 <= rate <= 1000:
        assert status_rate_from(status_rate_payload(rate)) == rate
        return
    with pytest.raises(EncodeError, match='STATUS_RATE rate'):
        status_rate_payload(rate)  # type: ignore[arg-type]


@pytest.mark.parametrize(('values', 'match'), [
    ([[1.0, 2.0]], r'SETPOINT positions: expected a 1-D sequence of numbers, got shape \(1, 2\)'),
    (['a', 'b'], 'SETPOINT positions: expected numbers'),
    ([10**400], 'SETPOINT positions: expected numbers'),
])
def test_setpoint_refuses_what_is_not_a_vector_of_numbers(values: list, match: str) -> None:
    with pytest.raises(EncodeError, match=match):
        joints_payload(values)


def test_to_micro_names_field_value_and_range() -> None:
    with pytest.raises(EncodeError) as info:
        to_micro([0.0, 2148.0], 'SETPOINT')
    assert str(info.value) == ('SETPOINT position[1] = 2148.0 m or rad is outside the range of '
                               'an int32 in µm or µrad: allowed -2147.483648 to 2147.483647 m or rad')
    with pytest.raises(EncodeError, match=r'POSE translation\[0\] = nan m is not a finite number'):
        pose_payload([math.nan, 0, 0], [0, 0, 0])
    assert to_micro([MICRO_MAX, MICRO_MIN]) == [INT32_MAX, INT32_MIN]


def test_fault_names() -> None:
    assert fault_names(0) == []
    assert fault_names(0b101) == ['host heartbeat lost', 'drive fault']
    assert fault_names(1 << 9) == ['bit 9']


# ---------------------------------------------------------------- framing

BYTES = st.one_of(st.binary(max_size=40), st.binary(min_size=400, max_size=700))


@PROPERTY
@given(st.one_of(st.integers(-3, 300), st.floats(0, 10)), st.integers(-3, 70_000), BYTES)
def test_frames_round_trip_or_refuse(ftype: int, seq: int, payload: bytes) -> None:
    frame = Frame(ftype, seq, payload)
    if not (isinstance(ftype, int) and 0 <= ftype <= 255 and 0 <= seq <= 0xFFFF
            and len(payload) <= MAX_PAYLOAD):
        with pytest.raises(FrameError):
            encode(frame)
        return
    assert Decoder().feed(encode(frame)) == [frame]


def test_frames_refuse_a_payload_that_is_not_bytes() -> None:
    with pytest.raises(FrameError, match='payload must be bytes, got str'):
        encode(Frame(1, 1, 'abc'))  # type: ignore[arg-type]
    with pytest.raises(FrameError, match=r'sequence number 1\.5 is not an integer'):
        encode(Frame(1, 1.5))  # type: ignore[arg-type]


@PROPERTY
@given(st.binary(max_size=2000))
def test_the_decoder_takes_any_bytes(data: bytes) -> None:
    decoder = Decoder()
    frames = decoder.feed(data)
    for frame in frames:
        assert encode(frame) in data  # only what was on the line, checked
    assert decoder.pending <= len(data)


# ---------------------------------------------------------------- decoders


def sized(head: st.SearchStrategy[bytes], per_count: int, extra: int) -> st.SearchStrategy[bytes]:
    """Payloads that start with ``head`` whose last byte is a count n, followed by
    ``per_count * n + extra`` bytes: well-formed often, not always."""
    return head.flatmap(lambda h: st.binary(min_size=per_count * h[-1] + extra,
                                            max_size=per_count * h[-1] + extra).map(lambda b: h + b))


SETPOINTS = st.one_of(st.binary(max_size=40), sized(st.binary(min_size=1, max_size=1), 4, 0))
STATUSES = st.one_of(st.binary(max_size=60),
                     sized(st.builds(lambda t, s, f, n: t + bytes([s]) + f + bytes([n]),
                                     st.binary(min_size=8, max_size=8), st.integers(0, 7),
                                     st.binary(min_size=2, max_size=2), st.integers(0, 60)),
                           8, 24))


def decodes_or_says_why(decoder, payload: bytes):  # noqa: ANN001, ANN201
    """``decoder(payload)``, or None when it raised PayloadError (and nothing else)."""
    try:
        return decoder(payload)
    except PayloadError:
        return None


@PROPERTY
@given(SETPOINTS)
def test_setpoint_decoder_takes_any_bytes(payload: bytes) -> None:
    q = decodes_or_says_why(joints_from, payload)
    if q is not None and q.size <= SETPOINT_MAX_JOINTS:  # more never fit a frame
        assert joints_payload(q) == payload  # every int32 decodes and re-encodes exactly


@PROPERTY
@given(st.binary(max_size=40))
def test_pose_decoder_takes_any_bytes(payload: bytes) -> None:
    pose = decodes_or_says_why(pose_from, payload)
    assert (pose is None) == (len(payload) != 24)
    if pose is not None:
        assert pose_payload(*pose) == payload


@PROPERTY
@given(STATUSES)
def test_status_decoder_takes_any_bytes(payload: bytes) -> None:
    status = decodes_or_says_why(Status.unpack, payload)
    if status is not None and len(payload) <= MAX_PAYLOAD:  # more never fit a frame
        assert status.pack() == payload


@PROPERTY
@given(st.binary(max_size=MAX_PAYLOAD))
def test_hello_ack_nack_and_status_rate_decoders_take_any_bytes(payload: bytes) -> None:
    hello = decodes_or_says_why(HelloAck.unpack, payload)
    assert (hello is None) == (len(payload) < 4)
    if hello is not None and _utf8(payload[4:]):
        assert hello.pack() == payload
    answer = decodes_or_says_why(unpack_nack, payload)
    if answer is not None and _utf8(payload[3:]) and len(payload) - 3 <= NACK_TEXT_BYTES:
        assert nack(*answer) == payload
    rate = decodes_or_says_why(status_rate_from, payload)
    if rate is not None:
        assert status_rate_payload(rate) == payload


def _utf8(data: bytes) -> bool:
    try:
        data.decode()
    except UnicodeDecodeError:
        return False
    return True


@pytest.mark.parametrize(('decoder', 'payload', 'match'), [
    (joints_from, b'', 'empty setpoint'),
    (joints_from, b'\x02\x00', 'setpoint of 2 joints needs 9 bytes, got 2'),
    (pose_from, b'\x00' * 23, 'POSE needs 24 bytes, got 23'),
    (Status.unpack, b'\x00' * 5, 'short STATUS'),
    (Status.unpack, b'\x00' * 8 + b'\x09' + b'\x00\x00\x00' + b'\x00' * 24, 'unknown device state 9'),
    (HelloAck.unpack, b'\x01', 'short HELLO_ACK'),
    (unpack_nack, b'\x01\x00', 'short NACK'),
    (unpack_nack, b'\x01\x00\x09why', 'unknown NACK reason 9'),
    (status_rate_from, b'\x00', 'STATUS_RATE takes a uint16, got 1 bytes'),
    (status_rate_from, b'\x00\x00', 'status rate 0 outside 1..1000 Hz'),
])
def test_decoders_say_what_is_wrong(decoder, payload: bytes, match: str) -> None:  # noqa: ANN001
    with pytest.raises(PayloadError, match=match):
        decoder(payload)


def test_the_errors_are_one_family() -> None:
    for error in (EncodeError, FrameError, PayloadError):
        assert issubclass(error, ProtocolError) and issubclass(error, ValueError)
    for error in (ProtocolError, SettingError):
        assert issubclass(error, BridgeError) and issubclass(error, ValueError)
    assert not issubclass(SettingError, ProtocolError)


def test_a_refusal_says_what_it_caught() -> None:
    """``raise ... from err``: the error that caused a refusal stays attached to it."""
    with pytest.raises(EncodeError) as caught:
        joints_payload(['a', 'b'])
    assert isinstance(caught.value.__cause__, ValueError)
    with pytest.raises(FrameError) as framed:
        encode(Frame(1.5, 0))  # type: ignore[arg-type]  # a float type: what encode refuses
    assert isinstance(framed.value.__cause__, TypeError)
