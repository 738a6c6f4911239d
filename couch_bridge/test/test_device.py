"""The device engine without I/O: handshake, exactly once, e-stop first, watchdog, refusals."""

from __future__ import annotations

import struct

import numpy as np

from couch_bridge.device import CouchDevice
from couch_bridge.framing import Decoder, Frame, encode
from couch_bridge.messages import (
    FAULT_HEARTBEAT,
    DeviceState,
    HelloAck,
    Nack,
    Status,
    T,
    joints_payload,
    unpack_nack,
)
from couch_sim.plant import Plant, PlantMode, default_parameters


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
