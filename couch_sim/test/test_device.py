"""The device engine without I/O: handshake, exactly once, e-stop first, watchdog, refusals,
and nothing it receives or encodes kills it."""

from __future__ import annotations

import functools
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from couch_bridge.errors import EncodeError
from couch_bridge.framing import Decoder, Frame, encode
from couch_bridge.messages import (
    FAULT_HEARTBEAT,
    DeviceState,
    HelloAck,
    Nack,
    Status,
    T,
    joints_payload,
    status_rate_payload,
    unpack_nack,
)
from couch_sim.device.engine import CouchDevice
from couch_sim.plant.core import Plant, PlantMode, default_parameters


def device() -> tuple[CouchDevice, Decoder]:
    return CouchDevice(Plant(default_parameters('pps'))), Decoder()


def send(dev: CouchDevice, dec: Decoder, ftype: T, seq: int, payload: bytes = b'',
         now: float = 0.0) -> list[Frame]:
    dev.receive(encode(Frame(int(ftype), seq, payload)), now)
    return [f for f in dec.feed(dev.outgoing()) if f.type in (T.ACK, T.NACK, T.HELLO_ACK)]


def test_nothing_before_hello_then_identity() -> None:
    dev, dec = device()
    (answer,) = send(dev, dec, T.ENABLE, 5, b'\x01')
    assert answer.type == T.NACK and unpack_nack(answer.payload)[1] is Nack.NOT_ALLOWED
    (bad,) = send(dev, dec, T.HELLO, 6, b'\x02')
    assert unpack_nack(bad.payload)[1] is Nack.UNSUPPORTED_VERSION
    (hello,) = send(dev, dec, T.HELLO, 7, b'\x01host')
    ack = HelloAck.unpack(hello.payload)
    assert hello.seq == 7 and ack.model == 'pps' and ack.joints == 6


def test_each_sequence_number_executes_once() -> None:
    dev, dec = device()
    send(dev, dec, T.HELLO, 1, b'\x01')
    send(dev, dec, T.ENABLE, 2, b'\x01')
    for _ in range(3):  # a command and two retries of it
        (answer,) = send(dev, dec, T.SETPOINT, 3, joints_payload(np.full(6, 0.01)))
        assert answer.type == T.ACK and struct.unpack('<H', answer.payload)[0] == 3
    assert dev.executed_counts[3] == 1
    assert np.allclose(dev.plant.reference[0], 0.01)


def test_refusals_hold_the_couch() -> None:
    dev, dec = device()
    send(dev, dec, T.HELLO, 1, b'\x01')
    (answer,) = send(dev, dec, T.SETPOINT, 2, joints_payload(np.full(6, 0.01)))
    assert unpack_nack(answer.payload)[1] is Nack.NOT_ALLOWED  # not enabled
    send(dev, dec, T.ENABLE, 3, b'\x01')
    (answer,) = send(dev, dec, T.SETPOINT, 4, joints_payload(np.full(6, 9.0)))
    assert unpack_nack(answer.payload)[1] is Nack.OUT_OF_LIMITS
    (answer,) = send(dev, dec, T.SETPOINT, 5, b'\x06\x00')
    assert unpack_nack(answer.payload)[1] is Nack.BAD_PAYLOAD
    (answer,) = send(dev, dec, 0x42, 6)  # type: ignore[arg-type]
    assert unpack_nack(answer.payload)[1] is Nack.UNKNOWN_TYPE
    assert np.allclose(dev.plant.reference, 0.0)


def test_estop_is_acted_on_before_what_came_with_it() -> None:
    dev, dec = device()
    send(dev, dec, T.HELLO, 1, b'\x01')
    send(dev, dec, T.ENABLE, 2, b'\x01')
    burst = encode(Frame(int(T.SETPOINT), 3, joints_payload(np.full(6, 0.02)))) + \
        encode(Frame(int(T.ESTOP), 4))
    dev.receive(burst, 0.0)
    assert dev.plant.mode is PlantMode.ESTOPPED and dev.state is DeviceState.ESTOPPED
    assert np.allclose(dev.plant.reference, 0.0)  # the setpoint behind it was refused
    answers = [f for f in dec.feed(dev.outgoing()) if f.type in (T.ACK, T.NACK)]
    assert [f.seq for f in answers] == [4, 3] and answers[1].type == T.NACK


def test_host_silence_stops_the_couch_and_reports_it() -> None:
    dev, dec = device()
    send(dev, dec, T.HELLO, 1, b'\x01', now=0.0)
    send(dev, dec, T.ENABLE, 2, b'\x01', now=0.0)
    send(dev, dec, T.SETPOINT, 3, joints_payload(np.full(6, 0.05)), now=0.0)
    for k in range(1, 1001):  # one second, no host frame
        dev.plant.step()
        dev.tick(k * 1e-3)
    assert dev.plant.mode is PlantMode.STOPPED and dev.faults & FAULT_HEARTBEAT
    statuses = [Status.unpack(f.payload) for f in dec.feed(dev.outgoing()) if f.type == T.STATUS]
    assert statuses[-1].state is DeviceState.FAULT and statuses[-1].faults & FAULT_HEARTBEAT
    assert 90 <= len(statuses) <= 110  # 100 Hz


def _moving(dev: CouchDevice, dec: Decoder) -> None:
    """Enabled, on a move of every joint, 0.3 s after the leading joint reached full speed."""
    params = dev.plant.params
    send(dev, dec, T.HELLO, 1, b'\x01')
    send(dev, dec, T.ENABLE, 2, b'\x01')
    goal = np.array([1.0, -0.7, 0.5, -0.85, 0.4, -0.6]) * params.speed_limit * 3.0
    (answer,) = send(dev, dec, T.SETPOINT, 3, joints_payload(goal))
    assert answer.type == T.ACK
    dev.plant.run(round((params.command_delay_s + 0.5 + 0.3) / params.step_s))
    assert np.max(np.abs(dev.plant.trajectory_velocity) / params.speed_limit) == pytest.approx(1.0)


def _braking_peak(dev: CouchDevice, steps: int) -> float:
    """The peak |measured joint acceleration| over ``steps`` steps, relative to the limits."""
    plant = dev.plant
    velocity = [plant.joint_velocities[0].copy()]
    for _ in range(steps):
        plant.step()
        velocity.append(plant.joint_velocities[0].copy())
    acceleration = np.abs(np.diff(velocity, axis=0)) / plant.params.step_s
    return float((acceleration / plant.params.accel_limit).max())


@pytest.mark.parametrize('commands', [(T.STOP, T.RESET), (T.ENABLE,), (T.RESET,)],
                         ids=['stop then reset', 'enable 0', 'reset while enabled'])
def test_the_commands_that_disable_a_moving_couch_brake_it_within_its_limits(
        commands: tuple[T, ...]) -> None:
    """Issue 30: the device's RESET (and ENABLE 0, a stop and a reset in one) froze the
    plant's trajectory at the measured joints, and the couch stopped at 40 times its
    acceleration limit."""
    dev, dec = device()
    _moving(dev, dec)
    peak = 0.0
    for seq, command in enumerate(commands, start=4):
        (answer,) = send(dev, dec, command, seq, b'\x00' if command is T.ENABLE else b'')
        assert answer.type == T.ACK
        peak = max(peak, _braking_peak(dev, 10))
    peak = max(peak, _braking_peak(dev, 2000))
    assert peak <= 1.1
    assert dev.state is DeviceState.DISABLED and dev.plant.mode is PlantMode.RUNNING
    assert (np.abs(dev.plant.joint_velocities) < 0.01 * dev.plant.params.speed_limit).all()


def test_enable_0_does_not_release_an_estop() -> None:
    """ENABLE 0 did: its reset of the plant released the brakes, and ENABLE 1 then enabled
    the couch without a RESET."""
    dev, dec = device()
    send(dev, dec, T.HELLO, 1, b'\x01')
    send(dev, dec, T.ENABLE, 2, b'\x01')
    send(dev, dec, T.ESTOP, 3)
    (answer,) = send(dev, dec, T.ENABLE, 4, b'\x00')
    assert answer.type == T.ACK  # disabled it is
    assert dev.state is DeviceState.ESTOPPED and dev.plant.mode is PlantMode.ESTOPPED
    (answer,) = send(dev, dec, T.ENABLE, 5, b'\x01')
    assert unpack_nack(answer.payload)[1] is Nack.NOT_ALLOWED
    send(dev, dec, T.RESET, 6)
    (answer,) = send(dev, dec, T.ENABLE, 7, b'\x01')
    assert answer.type == T.ACK and dev.state is DeviceState.ENABLED


def test_pose_references_are_converted_by_the_device() -> None:
    from couch_bridge.messages import pose_payload

    dev, dec = device()
    send(dev, dec, T.HELLO, 1, b'\x01')
    send(dev, dec, T.ENABLE, 2, b'\x01')
    (answer,) = send(dev, dec, T.POSE, 3, pose_payload(np.array([0.01, 0.0, 0.0]), np.zeros(3)))
    assert answer.type == T.ACK
    assert np.isclose(dev.plant.reference[0][0], 0.01)
    (answer,) = send(dev, dec, T.POSE, 4, pose_payload(np.array([5.0, 0.0, 0.0]), np.zeros(3)))
    assert unpack_nack(answer.payload)[1] is Nack.OUT_OF_LIMITS


def test_a_status_that_does_not_encode_is_not_sent_and_the_device_lives() -> None:
    dev, dec = device()
    send(dev, dec, T.HELLO, 1, b'\x01')
    dev.tick(0.0)
    assert [f for f in dec.feed(dev.outgoing()) if f.type == T.STATUS]  # one, as it should
    honest = dev.status

    def beyond() -> Status:  # a plant state no int32 of µm carries
        s = honest()
        return Status(s.time_us, s.state, s.faults, np.full(6, 3000.0), s.velocities,
                      s.translation_m, s.rotvec_rad)

    dev.status = beyond  # type: ignore[method-assign]
    for k in range(1, 31):
        dev.tick(k * 0.01)
    frames = dec.feed(dev.outgoing())
    assert not [f for f in frames if f.type == T.STATUS]  # nothing sent rather than a lie
    assert [f for f in frames if f.type == T.DEVICE_HEARTBEAT]  # but the device lives
    assert dev.encode_errors >= 25
    assert dev.last_encode_error.startswith('STATUS position[0] = 3000.0 m or rad is outside')
    # The device still answers commands, and sends status again once its state encodes.
    (answer,) = send(dev, dec, T.ENABLE, 2, b'\x01', now=0.31)
    assert answer.type == T.ACK
    dev.status = honest  # type: ignore[method-assign]
    dev.tick(0.5)
    assert [f for f in dec.feed(dev.outgoing()) if f.type == T.STATUS]


def _on_a_move() -> tuple[CouchDevice, Decoder]:
    """A device enabled and sent a setpoint at device time 0 that moves every joint at its
    speed limit for seconds; its host watchdog out of the way (10 s)."""
    dev, dec = CouchDevice(Plant(default_parameters('pps')), host_timeout_s=10.0), Decoder()
    send(dev, dec, T.HELLO, 1, b'\x01')
    send(dev, dec, T.ENABLE, 2, b'\x01')
    goal = np.array([1.0, -0.7, 0.5, -0.85, 0.4, -0.6]) * dev.plant.params.speed_limit * 3.0
    (answer,) = send(dev, dec, T.SETPOINT, 3, joints_payload(goal))
    assert answer.type == T.ACK
    return dev, dec


def test_after_a_hold_up_each_status_has_the_positions_of_its_stamp() -> None:
    """Issue 31: the device's loop held up 0.3 s (no step, no tick), then late by a few ms
    at every pass: every status carries the positions a device never held up had at the
    time it is stamped, and the first one after the hold-up is stamped at its end (the
    plant stepped through it), not with the positions of before it."""
    steady, _ = _on_a_move()
    at_step = [steady.plant.joints[0].copy()]  # the couch after each step k, at k ms
    for _ in range(1500):
        steady.plant.step()
        at_step.append(steady.plant.joints[0].copy())
    held, dec = _on_a_move()
    times = [k * 1e-3 for k in range(401)]  # on time up to 0.4 s
    # Held up 0.3 s, then passes a few ms late and two within one step (the stream, behind
    # after the hold-up, is due at each).
    times += [0.7, 0.7034, 0.7036, 0.7101, 0.7168]
    times += [0.72 + 0.0067 * k for k in range(100)]
    statuses = []
    for now_s in times:
        held.tick(now_s)
        statuses += [Status.unpack(f.payload) for f in dec.feed(held.outgoing())
                     if f.type == T.STATUS]
        if statuses and statuses[-1].time_us > round(now_s * 1e6):
            pytest.fail(f'a status stamped {statuses[-1].time_us} µs at {now_s} s')
    assert len(statuses) > 100
    stamps = [s.time_us for s in statuses]
    assert stamps == sorted(set(stamps))  # each later than the last: none out of order
    for status in statuses:
        k, rest = divmod(status.time_us, 1000)  # the stamp is a step's time, to the µs
        assert rest == 0, status.time_us
        # To the µm: the protocol's resolution.
        assert np.abs(status.positions - at_step[k]).max() <= 0.51e-6, (status.time_us,
                                                                        status.positions, at_step[k])
    after = next(s for s in statuses if s.time_us > 400_000)
    assert after.time_us == 700_000  # the hold-up's end, not its start
    # What the hold-up would have hidden: the couch moved on by centimetres meanwhile.
    assert np.abs(after.positions - at_step[400]).max() > 0.01


def test_a_command_after_a_hold_up_acts_on_the_couch_of_its_arrival() -> None:
    """An e-stop that arrives after a hold-up brakes the couch where it is then, not where it
    was before the hold-up."""
    steady, _ = _on_a_move()
    steady.plant.run(700)
    here = steady.plant.joints[0].copy()
    held, dec = _on_a_move()
    held.tick(0.4)
    send(held, dec, T.ESTOP, 4, now=0.7)
    assert held.plant.steps == 700 and held.plant.mode is PlantMode.ESTOPPED
    assert np.array_equal(held.plant.joints[0], here)


def test_the_plant_catches_up_at_most_max_catch_up_s_at_once() -> None:
    """A device time far ahead (a clock that leaps) steps the plant by at most 1 s per call,
    and the status says the plant's time, not the device's."""
    dev, dec = device()
    send(dev, dec, T.HELLO, 1, b'\x01')
    dev.tick(100.0)
    (status,) = [Status.unpack(f.payload) for f in dec.feed(dev.outgoing()) if f.type == T.STATUS]
    assert dev.plant.steps == 1000 and status.time_us == 1_000_000
    assert dev.advance(100.0) == 1000 and dev.advance(0.5) == 0  # never stepped back


@pytest.mark.parametrize('rate', [0, 1001, 70_000])
def test_the_device_refuses_a_status_rate_the_protocol_cannot_carry(rate: int) -> None:
    with pytest.raises(EncodeError, match=f'STATUS_RATE rate = {rate} Hz is outside 1..1000 Hz'):
        CouchDevice(Plant(default_parameters('pps')), status_rate_hz=rate)


def test_the_device_refuses_an_identity_too_long_for_hello_ack() -> None:
    with pytest.raises(EncodeError, match='HELLO_ACK identity of 6.. bytes: at most 508'):
        CouchDevice(Plant(default_parameters('pps')), device_id='x' * 600)


def test_status_rate_commands_are_checked() -> None:
    dev, dec = device()
    send(dev, dec, T.HELLO, 1, b'\x01')
    (answer,) = send(dev, dec, T.STATUS_RATE, 2, struct.pack('<H', 5000))
    assert unpack_nack(answer.payload)[1:] == (Nack.BAD_PAYLOAD, 'status rate 5000 outside 1..1000 Hz')
    (answer,) = send(dev, dec, T.STATUS_RATE, 3, status_rate_payload(250))
    assert answer.type == T.ACK and dev.status_rate_hz == 250


@functools.cache
def shared_device() -> tuple[CouchDevice, Decoder]:
    """One device for all examples (a plant each time would cost more than the test)."""
    return device()


COMMAND_TYPES = st.one_of(st.sampled_from(sorted(int(t) for t in T)), st.integers(0, 255))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(COMMAND_TYPES, st.integers(0, 0xFFFF),
                          st.one_of(st.binary(max_size=30), st.binary(min_size=20, max_size=512))),
                min_size=1, max_size=10))
def test_any_frames_are_answered_and_never_kill_the_device(
        frames: list[tuple[int, int, bytes]]) -> None:
    """Whatever arrives, the device answers every command with ACK or NACK under its sequence
    number (heartbeats are not answered) and the couch stays within its limits."""
    dev, dec = shared_device()
    send(dev, dec, T.HELLO, 0, b'\x01')
    for ftype, seq, payload in frames:
        answers = send(dev, dec, ftype, seq, payload)  # type: ignore[arg-type]
        if ftype == T.HEARTBEAT:
            assert answers == []
        else:
            assert [a.seq for a in answers] == [seq] and answers[0].type in (T.ACK, T.NACK, T.HELLO_ACK)
        dev.plant.step()
        dev.tick(dev.plant.time_s)
    assert np.all(np.isfinite(dev.plant.reference))
    assert dev.encode_errors == 0



@pytest.mark.parametrize('device_id', ['a;b', 'x' * 600])
def test_a_device_id_the_handshake_cannot_carry_is_refused_at_the_start(
        device_id: str, capsys: pytest.CaptureFixture[str]) -> None:
    from couch_sim.device.mock_device import main

    assert main(['--device-id', device_id]) == 2
    assert '--device-id must have no ";"' in capsys.readouterr().err


@pytest.mark.parametrize(('args', 'why'), [
    (['--thread-priority', '100'], 'thread priority must be 0 (off) or 1..99'),
    (['--thread-priority', '-3'], 'thread priority must be 0 (off) or 1..99'),
    (['--cpu', '4096'], 'CPU affinity [4096]: this machine has CPUs 0..'),
    (['--cpu', '-2'], 'CPU affinity [-2]: this machine has CPUs 0..'),
])
def test_a_scheduling_request_the_system_cannot_take_is_refused_at_the_start(
        args: list[str], why: str, capsys: pytest.CaptureFixture[str]) -> None:
    from couch_sim.device.mock_device import main

    assert main(args) == 2
    assert why in capsys.readouterr().err
