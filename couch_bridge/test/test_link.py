"""The link protocol without a port, a thread or a clock: the test plays the device and the
time, byte for byte (``couch_bridge.link``)."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from couch_bridge import messages
from couch_bridge.errors import EncodeError, FrameError, SettingError
from couch_bridge.framing import MAX_PAYLOAD, SEND_WINDOW, Decoder, Frame, encode
from couch_bridge.link import (
    ESTOP_COPIES,
    HEARTBEAT_BYTES,
    HELLO_PAYLOAD,
    MAX_WAIT_S,
    OPEN_RETRY_S,
    PORT_ERROR_RETRY_S,
    Command,
    LinkProtocol,
    LinkSettings,
    LinkState,
    Outcome,
    Result,
    StateChanged,
    StatusReceived,
)
from couch_bridge.messages import DeviceState, HelloAck, Nack, Status, T

T0 = 1024.0  # any monotonic time: the core never reads a clock
#: Where a test counts polls, its times and timeouts are binary fractions (exact in floats),
#: so that "at least 125 ms later" is not missed by a rounding of 1e-16 s.
STEP_S = 1 / 128
HEXAPOD_A = 'hexapod;couch-A;firmware 1'


def link(**settings: object) -> LinkProtocol:
    return LinkProtocol(LinkSettings(port='ttyX', **settings), first_seq=100)  # type: ignore[arg-type]  # test's kwargs


def frames(data: bytes) -> list[Frame]:
    return Decoder().feed(data)


def types(data: bytes) -> list[T]:
    return [T(f.type) for f in frames(data)]


def answer(ftype: T, seq: int, payload: bytes | None = None) -> bytes:
    if payload is None:
        payload = messages.ack(seq) if ftype is T.ACK else b''
    return encode(Frame(int(ftype), seq, payload))


def hello_ack(seq: int, identity: str = HEXAPOD_A, rate_hz: int = 100) -> bytes:
    return answer(T.HELLO_ACK, seq, HelloAck(1, 6, rate_hz, identity).pack())


def status(time_us: int = 0, state: DeviceState = DeviceState.ENABLED) -> bytes:
    zeros = np.zeros(6)
    payload = Status(time_us, state, 0, zeros, zeros, np.zeros(3), np.zeros(3)).pack()
    return encode(Frame(int(T.STATUS), time_us & 0xFFFF, payload))


def connect(protocol: LinkProtocol, now_s: float = T0, identity: str = HEXAPOD_A) -> bytes:
    """Open the port, answer the HELLO, send one status; what the host wrote after the
    HELLO."""
    protocol.port_opened(now_s)
    (hello,) = frames(protocol.poll(now_s))
    protocol.receive(hello_ack(hello.seq, identity) + status(), now_s)
    return protocol.poll(now_s)


def sent(protocol: LinkProtocol, ftype: T, payload: bytes = b'', now_s: float = T0) -> Command:
    """A command queued and sent at ``now_s`` (on a connected link)."""
    command = protocol.command(ftype, payload)
    assert command.frame.seq in {f.seq for f in frames(protocol.poll(now_s))}
    return command


# -- handshake and link states

def test_the_handshake_goes_first_and_the_link_is_connected_once_statuses_flow() -> None:
    protocol = link()
    early = protocol.command(T.SETPOINT, messages.joints_payload(np.zeros(6)))
    protocol.port_opened(T0)
    assert (protocol.state, protocol.reason) == (LinkState.CONNECTING, 'ttyX open, handshake')
    (hello,) = frames(protocol.poll(T0))  # the SETPOINT waits for the handshake
    assert hello.type == T.HELLO and hello.payload == HELLO_PAYLOAD
    assert hello.seq == early.frame.seq + 1 and early.tries == 0
    protocol.receive(hello_ack(hello.seq), T0 + 0.01)
    assert protocol.identity is not None and protocol.identity.identity == HEXAPOD_A
    out = protocol.poll(T0 + 0.01)
    assert types(out) == [T.SETPOINT, T.HEARTBEAT] and early.tries == 1
    # Handshake done, no status yet: degraded, until the stream flows.
    assert (protocol.state, protocol.reason) == (LinkState.DEGRADED, 'status stream late')
    protocol.receive(status(7), T0 + 0.02)
    protocol.poll(T0 + 0.02)
    assert (protocol.state, protocol.reason) == (LinkState.CONNECTED, f'{HEXAPOD_A} on ttyX')
    events = protocol.take_events()
    assert [e.state for e in events if isinstance(e, StateChanged)] == [
        LinkState.CONNECTING, LinkState.DEGRADED, LinkState.CONNECTED]
    assert [e.status.time_us for e in events if isinstance(e, StatusReceived)] == [7]
    assert protocol.take_events() == []
    assert protocol.device_id == 'couch-A'


def test_statuses_before_the_handshake_are_not_taken() -> None:
    protocol = link()
    protocol.port_opened(T0)
    protocol.poll(T0)
    protocol.receive(status(1) + status(2), T0)
    assert protocol.latest is None and protocol.stats.early_statuses == 2
    assert not [e for e in protocol.take_events() if isinstance(e, StatusReceived)]


def test_the_host_asks_for_its_status_rate_after_every_handshake() -> None:
    protocol = link(status_rate_hz=20)
    for k in range(2):  # the first handshake, and one after a loss
        out = connect(protocol, T0 + 10 * k)
        rate = [f for f in frames(out) if f.type == T.STATUS_RATE]
        assert len(rate) == 1 and messages.status_rate_from(rate[0].payload) == 20
        protocol.poll(T0 + 10 * k + 1.0)  # silence: lost
        assert protocol.state is LinkState.LOST


def test_without_a_status_rate_of_its_own_the_host_sends_none() -> None:
    assert T.STATUS_RATE not in types(connect(link()))


def test_the_status_stream_late_degrades_the_link() -> None:
    """At 50 Hz (the device's rate, from its HELLO_ACK) the stream is late after 10 periods
    without a frame, 0.2 s."""
    protocol = link()
    protocol.port_opened(T0)
    (hello,) = frames(protocol.poll(T0))
    protocol.receive(hello_ack(hello.seq, rate_hz=50) + status(), T0)
    protocol.poll(T0 + 0.19)
    assert protocol.state is LinkState.CONNECTED
    protocol.poll(T0 + 0.21)
    assert (protocol.state, protocol.reason) == (LinkState.DEGRADED, 'status stream late')
    protocol.receive(status(), T0 + 0.22)
    protocol.poll(T0 + 0.22)
    assert protocol.state is LinkState.CONNECTED


# -- retries, timeouts, duplicates

def test_an_unanswered_command_is_retried_with_its_number_then_times_out() -> None:
    """Every ack timeout the same bytes again, ``retries`` times; one ack timeout after the
    last try, TIMEOUT."""
    protocol = link(ack_timeout_s=0.125, retries=8)
    connect(protocol)
    command = sent(protocol, T.STOP)
    ended: list[Result | None] = []
    command.add_done_callback(lambda c: ended.append(c.result))
    tries_at = []
    for k in range(1, 200):
        now = T0 + k * STEP_S
        protocol.receive(status(k), now)  # the device lives; only its answers are lost
        out = protocol.poll(now)
        if command.data in out:
            assert [f.seq for f in frames(out) if f.type == T.STOP] == [command.frame.seq]
            tries_at.append(now - T0)
        if now - T0 == 9 * 0.125 - STEP_S:
            assert not command.done
        if now - T0 == 9 * 0.125:
            assert command.done
    assert tries_at == [0.125 * k for k in range(1, 9)]
    assert ended == [Result(Outcome.TIMEOUT)] and command.tries == 9
    assert command.outcome is Outcome.TIMEOUT and not command.ok and command.answered_at_s is None
    assert (protocol.stats.retries, protocol.stats.timeouts) == (8, 1)
    assert protocol.in_flight == ()


def test_the_default_timing_is_the_protocols() -> None:
    """PROTOCOL.md and doc/bridge.md: a retry every 150 ms, 8 of them, a heartbeat every
    100 ms, the link lost after 500 ms of silence, a refused device asked again after 1 s."""
    settings = LinkSettings()
    assert (settings.ack_timeout_s, settings.retries, settings.heartbeat_s, settings.link_timeout_s,
            settings.wrong_device_retry_s) == (0.15, 8, 0.1, 0.5, 1.0)


def test_retries_degrade_the_link_for_a_second() -> None:
    protocol = link(ack_timeout_s=0.125)
    connect(protocol)
    command = sent(protocol, T.STOP)
    protocol.receive(status(), T0 + 0.125)
    assert command.data in protocol.poll(T0 + 0.125)  # a retry
    assert (protocol.state, protocol.reason) == (
        LinkState.DEGRADED, 'retries or corrupted frames in the last second')
    protocol.receive(answer(T.ACK, command.frame.seq), T0 + 0.25)
    for now in (T0 + 0.5, T0 + 1.125):
        protocol.receive(status(), now)
        protocol.poll(now)
        assert protocol.state is LinkState.DEGRADED, now
    protocol.receive(status(), T0 + 1.125 + STEP_S)
    protocol.poll(T0 + 1.125 + STEP_S)
    assert protocol.state is LinkState.CONNECTED


def test_a_second_answer_to_a_command_is_ignored() -> None:
    """A retry went because the first ACK was late; both ACKs come: the first ends the
    command, the second (and a NACK after it) change nothing."""
    protocol = link()
    connect(protocol)
    command = sent(protocol, T.SETPOINT, messages.joints_payload(np.zeros(6)))
    calls: list[Command] = []
    command.add_done_callback(calls.append)
    protocol.receive(status(), T0 + 0.15)
    protocol.poll(T0 + 0.15)
    seq = command.frame.seq
    protocol.receive(answer(T.ACK, seq), T0 + 0.16)
    assert command.result == Result(Outcome.ACK) and command.answered_at_s == T0 + 0.16
    protocol.receive(answer(T.ACK, seq) + answer(T.NACK, seq, messages.nack(seq, Nack.BAD_PAYLOAD, 'x')),
                     T0 + 0.17)
    assert command.result == Result(Outcome.ACK) and command.answered_at_s == T0 + 0.16
    assert calls == [command]
    assert (protocol.stats.acks, protocol.stats.nacks, protocol.stats.stray_answers) == (2, 0, 2)


def test_answers_to_numbers_not_in_flight_end_no_command() -> None:
    protocol = link()
    connect(protocol)
    command = sent(protocol, T.STOP)
    protocol.receive(answer(T.ACK, (command.frame.seq + 1) & 0xFFFF) +
                     answer(T.ACK, (command.frame.seq + 5000) & 0xFFFF), T0 + 0.01)
    assert not command.done and protocol.stats.stray_answers == 2
    assert protocol.in_flight == (command,)


def test_a_nack_carries_the_devices_reason() -> None:
    protocol = link()
    connect(protocol)
    refused = sent(protocol, T.SETPOINT, messages.joints_payload(np.full(6, 0.5)))
    garbled = sent(protocol, T.STOP)
    protocol.receive(
        answer(T.NACK, refused.frame.seq,
               messages.nack(refused.frame.seq, Nack.OUT_OF_LIMITS, 'base_leg_3 beyond 0.1 m')) +
        answer(T.NACK, garbled.frame.seq, b'\x00'), T0 + 0.01)
    assert refused.result == Result(Outcome.NACK, Nack.OUT_OF_LIMITS, 'base_leg_3 beyond 0.1 m')
    assert str(refused.result) == 'nack: out_of_limits: base_leg_3 beyond 0.1 m'
    assert garbled.result == Result(Outcome.NACK) and str(garbled.result) == 'nack'
    assert protocol.stats.nacks == 2


@pytest.mark.parametrize(('result', 'words'), [
    (Result(Outcome.ACK), 'ack'),
    (Result(Outcome.NACK, Nack.NOT_ALLOWED, 'no HELLO yet'), 'nack: not_allowed: no HELLO yet'),
    (Result(Outcome.NACK), 'nack'),
    (Result(Outcome.NACK, text='bad HELLO_ACK'), 'nack: bad HELLO_ACK'),
    (Result(Outcome.REFUSED, text='another device'), 'refused: another device'),
    (Result(Outcome.TIMEOUT), 'timeout'),
    (Result(Outcome.LOST), 'lost'),
])
def test_results_read_as_the_bridge_reports_them(result: Result, words: str) -> None:
    assert str(result) == words
    assert result.ok is (result.outcome is Outcome.ACK)


def test_every_outcome_has_its_words() -> None:
    assert {o.value for o in Outcome} == {'ack', 'nack', 'refused', 'timeout', 'lost'}
    for outcome in Outcome:
        assert str(Result(outcome)) == outcome.value


# -- e-stop priority and the send window

def test_an_estop_jumps_the_queue_and_goes_three_times() -> None:
    """The commands queued before it follow once it is answered: their numbers lie below
    its, which the send window (modulo 2**16) counts as far beyond it."""
    protocol = link()
    connect(protocol)
    setpoint = protocol.command(T.SETPOINT, messages.joints_payload(np.zeros(6)))
    stop = protocol.command(T.STOP)
    estop = protocol.command(T.ESTOP)
    assert protocol.queued == (estop, setpoint, stop)
    out = protocol.poll(T0 + 0.01)
    assert out == estop.data * ESTOP_COPIES
    assert estop.tries == 1 and not setpoint.tries and protocol.stats.window_waits == 2
    protocol.receive(status(), T0 + 0.16)
    retry = protocol.poll(T0 + 0.16)  # a retry goes once
    assert [f.seq for f in frames(retry) if f.type == T.ESTOP] == [estop.frame.seq]
    protocol.receive(answer(T.ACK, estop.frame.seq), T0 + 0.17)
    assert estop.ok
    assert types(protocol.poll(T0 + 0.17)) == [T.SETPOINT, T.STOP]


def test_nothing_goes_before_the_handshake_not_even_an_estop() -> None:
    protocol = link()
    protocol.port_opened(T0)
    stop = protocol.command(T.STOP)
    estop = protocol.command(T.ESTOP)
    (hello,) = frames(protocol.poll(T0))
    assert hello.type == T.HELLO and not estop.tries and not stop.tries
    protocol.receive(hello_ack(hello.seq), T0 + 0.01)
    assert types(protocol.poll(T0 + 0.01)) == [T.ESTOP] * 3 + [T.HEARTBEAT]
    protocol.receive(answer(T.ACK, estop.frame.seq), T0 + 0.02)
    assert types(protocol.poll(T0 + 0.02)) == [T.STOP]


@pytest.mark.parametrize('first_seq', [100, 65530])  # and across the wrap at 65 536
def test_the_send_window_holds_commands_but_not_an_estop(first_seq: int) -> None:
    protocol = LinkProtocol(LinkSettings(port='ttyX', retries=1000, link_timeout_s=100.0), first_seq)
    connect(protocol)
    commands = [protocol.command(T.SETPOINT, messages.joints_payload(np.zeros(6))) for _ in range(40)]
    out = protocol.poll(T0 + 0.01)
    first = commands[0].frame.seq
    assert [f.seq for f in frames(out) if f.type == T.SETPOINT] == [
        (first + k) & 0xFFFF for k in range(SEND_WINDOW)]
    assert protocol.stats.max_in_flight == SEND_WINDOW and protocol.stats.window_waits == 40 - SEND_WINDOW
    assert protocol.queued == tuple(commands[SEND_WINDOW:])
    # Retries do not move the window; the oldest answered does, by one.
    protocol.poll(T0 + 0.2)
    assert protocol.queued == tuple(commands[SEND_WINDOW:])
    protocol.receive(answer(T.ACK, first), T0 + 0.21)
    out = protocol.poll(T0 + 0.21)
    assert [f.seq for f in frames(out) if f.type == T.SETPOINT] == [(first + SEND_WINDOW) & 0xFFFF]
    estop = protocol.command(T.ESTOP)
    assert types(protocol.poll(T0 + 0.22))[:3] == [T.ESTOP] * 3 and estop.tries == 1


def test_a_command_that_does_not_fit_a_frame_takes_no_sequence_number() -> None:
    protocol = link()
    first = protocol.command(T.STOP)
    with pytest.raises(FrameError, match=f'payload of {MAX_PAYLOAD + 1} bytes exceeds {MAX_PAYLOAD}'):
        protocol.command(T.SETPOINT, b'\x00' * (MAX_PAYLOAD + 1))
    after = protocol.command(T.RESET)
    assert after.frame.seq == first.frame.seq + 1 and protocol.queued == (first, after)
    assert frames(after.data) == [after.frame]


# -- heartbeat and waiting

def test_heartbeats_go_every_period_after_the_handshake() -> None:
    protocol = link(heartbeat_s=0.125)
    protocol.port_opened(T0)
    protocol.poll(T0)
    beats = []
    for k in range(1, 192):  # 1.5 s, the handshake answered at 0.25 s
        now = T0 + k * STEP_S
        if k == 32:
            hello = protocol.in_flight[0]
            protocol.receive(hello_ack(hello.frame.seq), now)
        protocol.receive(status(k) if k >= 32 else b'', now)
        if protocol.poll(now).count(HEARTBEAT_BYTES):
            beats.append(now - T0)
    assert beats == [0.25 + 0.125 * k for k in range(10)]


def test_the_host_may_wait_until_the_next_retry_or_heartbeat() -> None:
    protocol = link(heartbeat_s=0.125, ack_timeout_s=0.25)
    connect(protocol)  # a heartbeat went at T0
    assert protocol.wait_s(T0) == MAX_WAIT_S
    assert protocol.wait_s(T0 + 0.123) == pytest.approx(0.002)
    assert protocol.wait_s(T0 + 0.2) == 0.0  # overdue
    protocol.receive(status(), T0 + 0.0625)
    sent(protocol, T.STOP, now_s=T0 + 0.0625)  # its retry is due at 0.3125 s
    for now in (T0 + 0.125, T0 + 0.25):
        protocol.receive(status(), now)
        assert HEARTBEAT_BYTES in protocol.poll(now)
    assert protocol.wait_s(T0 + 0.3105) == pytest.approx(0.002)  # the retry, before the heartbeat


# -- loss and reconnection

def test_silence_loses_the_link_and_ends_the_commands_in_flight() -> None:
    protocol = link()
    connect(protocol)
    command = sent(protocol, T.STOP)
    ended: list[Outcome | None] = []
    command.add_done_callback(lambda c: ended.append(c.outcome))
    protocol.poll(T0 + 0.5)
    assert protocol.state is not LinkState.LOST  # 0.5 s is not more than 0.5 s
    protocol.poll(T0 + 0.51)
    assert (protocol.state, protocol.reason) == (
        LinkState.LOST, 'nothing valid from the device for 0.51 s')
    assert not protocol.port_open and ended == [Outcome.LOST] and protocol.in_flight == ()
    assert protocol.poll(T0 + 0.52) == b'' and protocol.reopen_in_s(T0 + 0.52) == 0.0
    protocol.receive(status(), T0 + 0.52)  # nothing is read from a closed port
    assert protocol.stats.statuses == 1


def test_only_valid_frames_keep_the_link() -> None:
    protocol = link()
    connect(protocol)
    corrupted = bytearray(status())
    corrupted[-1] ^= 0xFF
    for k in range(1, 6):
        protocol.receive(bytes(corrupted) + b'\x00garbage', T0 + 0.1 * k)
        protocol.poll(T0 + 0.1 * k)
    assert protocol.state is LinkState.DEGRADED
    protocol.receive(bytes(corrupted), T0 + 0.51)
    protocol.poll(T0 + 0.51)
    assert protocol.state is LinkState.LOST and protocol.stats.bad_frames == 6


def test_after_a_loss_the_link_shakes_hands_again_and_sends_what_waited() -> None:
    protocol = link()
    connect(protocol)
    protocol.poll(T0 + 0.6)
    assert protocol.state is LinkState.LOST
    stop = protocol.command(T.STOP)  # as the bridge does on a lost link
    protocol.port_opened(T0 + 0.7)
    assert (protocol.state, protocol.identity) == (LinkState.CONNECTING, None)
    assert protocol.stats.reconnects == 1
    (hello,) = frames(protocol.poll(T0 + 0.7))
    assert hello.type == T.HELLO and not stop.tries
    protocol.receive(hello_ack(hello.seq) + status(), T0 + 0.71)
    assert types(protocol.poll(T0 + 0.71)) == [T.STOP, T.HEARTBEAT]
    assert protocol.state is LinkState.CONNECTED


def test_a_port_that_fails_is_lost_and_opened_again_later() -> None:
    protocol = link()
    protocol.open_failed('[Errno 2] No such file or directory', T0)
    assert (protocol.state, protocol.reason) == (
        LinkState.LOST, 'cannot open ttyX: [Errno 2] No such file or directory')
    assert protocol.reopen_in_s(T0) == pytest.approx(OPEN_RETRY_S)
    assert protocol.reopen_in_s(T0 + OPEN_RETRY_S) == 0.0
    connect(protocol, T0 + 1.0)
    command = sent(protocol, T.STOP, now_s=T0 + 1.0)
    protocol.port_failed('read failed: [Errno 5] Input/output error', T0 + 1.01)
    assert (protocol.state, protocol.reason) == (
        LinkState.LOST, 'port error: read failed: [Errno 5] Input/output error')
    assert command.outcome is Outcome.LOST and not protocol.port_open
    assert protocol.reopen_in_s(T0 + 1.01) == pytest.approx(PORT_ERROR_RETRY_S)


def test_closing_ends_every_command_not_answered_and_keeps_the_state() -> None:
    protocol = link()
    connect(protocol)
    in_flight = sent(protocol, T.STOP)
    queued = protocol.command(T.RESET)
    protocol.take_events()
    protocol.close()
    assert in_flight.outcome is Outcome.LOST and queued.outcome is Outcome.LOST
    assert protocol.state is LinkState.CONNECTED and protocol.take_events() == []
    assert protocol.queued == () and protocol.in_flight == ()


# -- which device

def test_a_device_of_another_model_is_refused_and_asked_again_later() -> None:
    protocol = link(model='hexapod', wrong_device_retry_s=0.3)
    protocol.port_opened(T0)
    (hello,) = frames(protocol.poll(T0))
    hello_command = protocol.in_flight[0]
    protocol.receive(hello_ack(hello.seq, 'pps;couch-P;fw') + status(), T0 + 0.01)
    wrong = "the device on ttyX is a 'pps' couch (pps;couch-P;fw), this host drives a 'hexapod' couch"
    assert hello_command.result == Result(Outcome.REFUSED, text=wrong)
    assert (protocol.state, protocol.reason) == (LinkState.LOST, wrong)
    assert not protocol.port_open and protocol.stats.wrong_devices == 1
    assert protocol.identity is None and protocol.latest is None and protocol.stats.early_statuses == 1
    assert protocol.reopen_in_s(T0 + 0.01) == pytest.approx(0.3)
    assert protocol.device_id is None


def test_after_a_reconnect_another_device_is_refused_and_the_first_one_taken_again() -> None:
    protocol = link()  # no device_id: the first that answers, then only that one
    connect(protocol)
    assert protocol.device_id == 'couch-A'
    protocol.poll(T0 + 0.6)  # lost
    protocol.port_opened(T0 + 1.0)
    (hello,) = frames(protocol.poll(T0 + 1.0))
    protocol.receive(hello_ack(hello.seq, 'hexapod;couch-B;fw 2'), T0 + 1.01)
    assert protocol.reason == ("another device answered on ttyX: 'couch-B' (hexapod;couch-B;fw 2), "
                               "this host drives 'couch-A'")
    assert protocol.state is LinkState.LOST and protocol.identity is None
    connect(protocol, T0 + 3.0)
    assert protocol.state is LinkState.CONNECTED and protocol.device_id == 'couch-A'


def test_a_hello_ack_that_does_not_decode_is_not_taken() -> None:
    protocol = link()
    protocol.port_opened(T0)
    (hello,) = frames(protocol.poll(T0))
    hello_command = protocol.in_flight[0]
    protocol.receive(answer(T.HELLO_ACK, hello.seq, b'\x01'), T0 + 0.01)
    assert str(hello_command.result) == 'nack: bad HELLO_ACK' and protocol.identity is None
    protocol.poll(T0 + 0.01)
    assert protocol.state is LinkState.CONNECTING


# -- corrupted frames

def test_corrupted_frames_are_counted_and_never_acted_on() -> None:
    protocol = link()
    connect(protocol)
    command = sent(protocol, T.STOP)
    corrupted = bytearray(answer(T.ACK, command.frame.seq))
    corrupted[-2] ^= 0x01  # the CRC
    undecodable_status = encode(Frame(int(T.STATUS), 1, b'\x00' * 5))
    before = protocol.latest
    protocol.receive(bytes(corrupted) + undecodable_status, T0 + 0.01)
    assert not command.done and protocol.latest is before
    assert protocol.stats.bad_frames == 2
    protocol.poll(T0 + 0.01)
    assert protocol.reason == 'retries or corrupted frames in the last second'
    protocol.receive(answer(T.ACK, command.frame.seq), T0 + 0.02)
    assert command.ok


# -- settings

@pytest.mark.parametrize(('setting', 'value', 'match'), [
    ('ack_timeout_s', 0.0, r'ack_timeout_s = 0.0: expected a finite time > 0 s'),
    ('heartbeat_s', float('nan'), r'heartbeat_s = nan: expected a finite time > 0 s'),
    ('link_timeout_s', -1.0, r'link_timeout_s = -1.0: expected a finite time > 0 s'),
    ('link_timeout_s', 'soon', r"link_timeout_s = 'soon': expected a finite time > 0 s"),
    ('wrong_device_retry_s', float('inf'), r'wrong_device_retry_s = inf: expected a finite time >= 0 s'),
    ('retries', -1, r'retries = -1: expected an integer >= 0'),
    ('retries', 2.5, r'retries = 2.5: expected an integer >= 0'),
])
def test_settings_out_of_range_are_refused(setting: str, value: object, match: str) -> None:
    with pytest.raises(SettingError, match=match):
        LinkSettings(**{setting: value})  # type: ignore[arg-type]  # values of the wrong type on purpose


def test_the_settings_allow_no_wait_before_asking_a_refused_device_again() -> None:
    assert LinkSettings(wrong_device_retry_s=0).wrong_device_retry_s == 0.0


@pytest.mark.parametrize('rate_hz', [0, 1001])
def test_a_status_rate_the_protocol_cannot_carry_is_refused(rate_hz: int) -> None:
    with pytest.raises(EncodeError, match=f'STATUS_RATE rate = {rate_hz} Hz'):
        LinkSettings(status_rate_hz=rate_hz)


def test_the_first_sequence_number_must_fit_the_field() -> None:
    with pytest.raises(EncodeError, match='first sequence number = 65536 is outside 0..65535'):
        LinkProtocol(LinkSettings(), 65536)


# -- purity

def test_the_link_protocol_reads_no_clock_and_touches_no_port() -> None:
    import couch_bridge.link as module

    tree = ast.parse(Path(module.__file__).read_text())
    imported = {alias.name.split('.')[0] for node in ast.walk(tree) if isinstance(node, ast.Import)
                for alias in node.names}
    imported |= {node.module.split('.')[0] for node in ast.walk(tree)
                 if isinstance(node, ast.ImportFrom) and node.module}
    assert not imported & {'rclpy', 'serial', 'time', 'datetime', 'threading', 'select', 'os',
                           'socket', 'asyncio'}, imported
