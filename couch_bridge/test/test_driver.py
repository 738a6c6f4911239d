"""The driver without a line: what cannot be framed is refused to the caller, never queued."""

from __future__ import annotations

import pytest

from couch_bridge.driver import CouchDriver
from couch_bridge.errors import EncodeError, FrameError
from couch_bridge.framing import MAX_PAYLOAD, Decoder
from couch_bridge.messages import T


def test_a_command_that_does_not_fit_a_frame_is_refused_at_once() -> None:
    driver = CouchDriver('loop://')  # not started: nothing is opened
    first = driver.command(T.STOP)
    with pytest.raises(FrameError, match=f'payload of {MAX_PAYLOAD + 1} bytes exceeds {MAX_PAYLOAD}'):
        driver.command(T.SETPOINT, b'\x00' * (MAX_PAYLOAD + 1))
    estop = driver.command(T.ESTOP)
    # Nothing of the refused command is queued, and it took no sequence number.
    assert [c.frame.type for c in driver._queue] == [T.ESTOP, T.STOP]
    assert estop.frame.seq == (first.frame.seq + 1) & 0xFFFF
    # The bytes on the line are made when the command is queued.
    assert Decoder().feed(estop.data) == [estop.frame]


@pytest.mark.parametrize('rate', [0, 1001, 70_000])
def test_the_driver_refuses_a_status_rate_the_protocol_cannot_carry(rate: int) -> None:
    with pytest.raises(EncodeError, match=f'STATUS_RATE rate = {rate} Hz'):
        CouchDriver('loop://', status_rate_hz=rate)

