"""The driver without a line: what cannot be framed is refused to the caller, never queued."""

from __future__ import annotations

import pytest

from couch_bridge.driver import CouchDriver, Outcome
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
    assert [c.frame.type for c in driver.link.queued] == [T.ESTOP, T.STOP]
    assert estop.frame.seq == (first.frame.seq + 1) & 0xFFFF
    # The bytes on the line are made when the command is queued.
    assert Decoder().feed(estop.data) == [estop.frame]


@pytest.mark.parametrize('rate', [0, 1001, 70_000])
def test_the_driver_refuses_a_status_rate_the_protocol_cannot_carry(rate: int) -> None:
    with pytest.raises(EncodeError, match=f'STATUS_RATE rate = {rate} Hz'):
        CouchDriver('loop://', status_rate_hz=rate)



def _hand_played_device(master: int, stop: object, name: str,
                        on_frame: object = None) -> object:
    """A device played by the test on the pty's master, in a thread: it greets the driver
    (a PPS called ``name``), sends a heartbeat every 10 ms, and hands every frame it reads
    to ``on_frame(frame)``."""
    import os
    import threading
    import time

    from couch_bridge.framing import Frame, encode
    from couch_bridge.messages import HelloAck

    def device() -> None:
        decoder, count = Decoder(), 0
        os.set_blocking(master, False)
        while not stop.is_set():  # type: ignore[attr-defined]
            try:
                data = os.read(master, 4096)
            except BlockingIOError:
                data = b''
            for frame in decoder.feed(data):
                if on_frame is not None:
                    on_frame(frame)  # type: ignore[operator]
                if frame.type == T.HELLO:
                    hello = HelloAck(1, 6, 50, f'pps;{name};by hand').pack()
                    os.write(master, encode(Frame(int(T.HELLO_ACK), frame.seq, hello)))
            count += 1
            os.write(master, encode(Frame(int(T.DEVICE_HEARTBEAT), count & 0xFFFF)))
            time.sleep(0.01)

    thread = threading.Thread(target=device, daemon=True)
    thread.start()
    return thread


def _close_all(driver: CouchDriver, stop: object, thread: object, *fds: int) -> None:
    """Close the driver, stop the hand-played device and close the pty."""
    import os

    driver.close()
    stop.set()  # type: ignore[attr-defined]
    thread.join(2)  # type: ignore[attr-defined]
    for fd in fds:
        os.close(fd)


def test_the_host_sends_no_further_than_its_window_beyond_an_unanswered_command() -> None:
    """PROTOCOL.md, Sequence numbers: the device remembers the last 64 numbers it executed.
    A host that went on sending while one command's ACKs were lost could retry it at a
    device that had forgotten it, and it would execute twice (the bit-error test caught 8
    in 1 727 on a loaded run: after a pause of the driver, its queued commands went out
    before its retries). Here the test is the device: it greets the driver, keeps the link
    alive, and answers nothing else."""
    import os
    import threading
    import time

    from couch_bridge.framing import REMEMBERED_SEQS, SEND_WINDOW, Frame, encode
    from couch_bridge.messages import ack, joints_payload

    assert 2 * SEND_WINDOW <= REMEMBERED_SEQS
    master, slave = os.openpty()
    driver = CouchDriver(os.ttyname(slave), ack_timeout_s=0.05, retries=1000,
                         link_timeout_s=5.0)
    seen: list[Frame] = []
    stop = threading.Event()
    thread = _hand_played_device(master, stop, 'window-test', seen.append)
    driver.start()
    try:
        assert driver.wait_connected(10), driver.reason
        commands = [driver.command(T.SETPOINT, joints_payload([0.0] * 6)) for _ in range(100)]
        time.sleep(0.5)  # ten ACK timeouts: every command in the window retried
        sent = {f.seq for f in seen if f.type == T.SETPOINT}
        first = commands[0].frame.seq
        assert sent == {(first + k) & 0xFFFF for k in range(SEND_WINDOW)}
        assert driver.stats.max_in_flight == SEND_WINDOW and driver.stats.window_waits > 0
        os.write(master, encode(Frame(int(T.ACK), first, ack(first))))  # the oldest answered
        time.sleep(0.3)
        sent = {f.seq for f in seen if f.type == T.SETPOINT}
        assert commands[0].wait(1) is Outcome.ACK
        assert sent == {(first + k) & 0xFFFF for k in range(SEND_WINDOW + 1)}
        estop = driver.command(T.ESTOP)  # an e-stop never waits for the window
        time.sleep(0.2)
        assert estop.frame.seq in {f.seq for f in seen if f.type == T.ESTOP}
    finally:
        _close_all(driver, stop, thread, master, slave)


def test_an_idle_driver_waits_for_input_and_a_command_wakes_it() -> None:
    """The I/O thread blocks on the port and its wake pipe between passes: with a device
    that sends a heartbeat every 10 ms, half a second takes a few dozen passes (at most one
    per 5 ms, plus one per frame), not the thousand of a 0.5 ms poll; a command queued
    meanwhile goes out and is answered."""
    import os
    import threading
    import time

    from couch_bridge.framing import Frame, encode
    from couch_bridge.messages import ack

    master, slave = os.openpty()
    driver = CouchDriver(os.ttyname(slave), link_timeout_s=5.0)
    stop = threading.Event()

    def answer(frame: Frame) -> None:
        if frame.type == T.STOP:
            os.write(master, encode(Frame(int(T.ACK), frame.seq, ack(frame.seq))))
    thread = _hand_played_device(master, stop, 'idle-test', answer)
    driver.start()
    try:
        assert driver.wait_connected(10), driver.reason
        before = driver.stats.passes
        time.sleep(0.5)
        passes = driver.stats.passes - before
        assert 0 < passes < 400, passes
        assert driver.command(T.STOP).wait(2) is Outcome.ACK
    finally:
        _close_all(driver, stop, thread, master, slave)
