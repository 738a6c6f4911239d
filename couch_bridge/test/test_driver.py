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


class FakePort:
    """A device in memory behind the Transport interface (no file descriptor: the driver
    polls it): it answers HELLO with a hexapod's HELLO_ACK, every other command with ACK
    (or nothing, for the types in ``silent``), and sends a status every 20 ms."""

    def __init__(self, silent: tuple[T, ...] = ()) -> None:
        import threading

        self.silent = silent
        self.lock = threading.Lock()
        self.to_host = bytearray()
        self.written = bytearray()
        self.decoder = Decoder()
        self.last_status_s = 0.0
        self.fail_reads = False
        self.closed = False

    @property
    def in_waiting(self) -> int:
        return len(self.to_host)

    def read(self, size: int = 1, /) -> bytes:
        import time

        import numpy as np

        from couch_bridge.framing import Frame, encode
        from couch_bridge.messages import DeviceState, Status

        if self.fail_reads:
            raise OSError('read failed: [Errno 5] Input/output error')
        with self.lock:
            if time.monotonic() - self.last_status_s > 0.02:
                self.last_status_s = time.monotonic()
                zeros = np.zeros(6)
                status = Status(0, DeviceState.ENABLED, 0, zeros, zeros, np.zeros(3), np.zeros(3))
                self.to_host += encode(Frame(int(T.STATUS), 0, status.pack()))
            data, self.to_host = bytes(self.to_host[:size]), self.to_host[size:]
        return data

    def write(self, data: bytes, /) -> int:
        from couch_bridge.framing import Frame, encode
        from couch_bridge.messages import HelloAck, ack

        with self.lock:
            self.written += data
            for frame in self.decoder.feed(data):
                if frame.type == T.HELLO:
                    payload = HelloAck(1, 6, 50, 'hexapod;fake-1;in memory').pack()
                    self.to_host += encode(Frame(int(T.HELLO_ACK), frame.seq, payload))
                elif frame.type != T.HEARTBEAT and T(frame.type) not in self.silent:
                    self.to_host += encode(Frame(int(T.ACK), frame.seq, ack(frame.seq)))
        return len(data)

    def fileno(self) -> int:
        raise OSError('no file descriptor')

    def close(self) -> None:
        self.closed = True


def test_the_driver_runs_over_any_transport_and_reopens_it() -> None:
    """No port, no pty: the Transport interface is all the driver needs. A port that fails to
    open is tried again 0.2 s later; one whose reads fail is lost, closed and opened anew;
    a command the device never answers times out after its retries."""
    import time

    from couch_bridge.link import LinkState

    ports: list[FakePort] = []
    attempts: list[float] = []
    changes: list[tuple[LinkState, str]] = []

    def open_transport() -> FakePort:
        attempts.append(time.monotonic())
        if len(attempts) == 1:
            raise OSError('[Errno 2] No such file or directory')
        ports.append(FakePort(silent=(T.RESET,)))
        return ports[-1]

    driver = CouchDriver('fake', ack_timeout_s=0.02, retries=2, open_transport=open_transport,
                         on_state=lambda state, reason: changes.append((state, reason)))
    driver.start()
    try:
        assert driver.wait_connected(5), driver.reason
        assert changes[0] == (LinkState.LOST, 'cannot open fake: [Errno 2] No such file or directory')
        assert attempts[1] - attempts[0] >= 0.19
        assert driver.identity is not None and driver.device_id == 'fake-1'
        stop = driver.command(T.STOP)
        assert stop.wait(2) is Outcome.ACK and stop.answered_at_s is not None
        reset = driver.command(T.RESET)
        assert reset.wait(2) is Outcome.TIMEOUT and reset.tries == 3
        assert Decoder().feed(bytes(ports[0].written)).count(reset.frame) == 3
        ports[0].fail_reads = True
        deadline = time.monotonic() + 5
        while len(ports) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert ports[0].closed and len(ports) == 2
        assert (LinkState.LOST, 'port error: read failed: [Errno 5] Input/output error') in changes
        assert driver.wait_connected(5)
        assert driver.command(T.STOP).wait(2) is Outcome.ACK
    finally:
        driver.close()
    assert ports[1].closed
    assert driver.command(T.STOP).wait(0.1) is None  # a closed driver sends nothing
