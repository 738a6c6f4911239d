"""The host side of the protocol, on pyserial: :class:`CouchDriver`.

The port is a setting: a device path (``/dev/ttyUSB0``), a pty path, or any pyserial URL
(``serial.serial_for_url``), so the same code runs against real hardware and the mock
device. One thread does all I/O. Commands are framed with a new sequence number, retried
with the same number until acknowledged (the device executes each number at most once),
and completed with ACK, NACK or a timeout. A command is framed when it is queued, so that
one that cannot be framed is refused to the caller (``FrameError``) and never reaches the
I/O thread. ESTOP jumps the queue and goes three times. A heartbeat goes every 100 ms.
With ``status_rate_hz``, every handshake is followed by a STATUS_RATE command. The link
state is ``connecting`` (port opening, handshake), ``connected``, ``degraded`` (retries or
corrupted frames within the last second, or the status stream late) or ``lost`` (nothing
valid for ``link_timeout_s``, or the port gone); after a loss the driver reopens the port
and shakes hands again, by itself.
"""

from __future__ import annotations

import enum
import os
import select
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import serial

from couch_bridge.framing import SEND_WINDOW, Decoder, Frame, encode
from couch_bridge.messages import (
    PROTOCOL_VERSION,
    HelloAck,
    PayloadError,
    Status,
    T,
    status_rate_payload,
    unpack_nack,
)
from couch_interfaces.realtime import RealtimePolicy, RealtimeRequest, make_process_realtime


class LinkState(enum.Enum):
    CONNECTING = 'connecting'
    CONNECTED = 'connected'
    DEGRADED = 'degraded'
    LOST = 'lost'


@dataclass
class Command:
    """A command in flight; ``wait()`` for its outcome."""

    frame: Frame
    data: bytes = b''  # the frame's bytes on the line
    tries: int = 0
    sent_at: float = 0.0
    created: float = field(default_factory=time.monotonic)
    outcome: str | None = None  # 'ack', 'nack: ...', 'timeout', 'lost'
    done: threading.Event = field(default_factory=threading.Event)
    answered_at: float | None = None

    def wait(self, timeout_s: float | None = None) -> str | None:
        self.done.wait(timeout_s)
        return self.outcome

    @property
    def ok(self) -> bool:
        return self.outcome == 'ack'


@dataclass
class DriverStats:
    sent: int = 0
    retries: int = 0
    acks: int = 0
    nacks: int = 0
    timeouts: int = 0
    statuses: int = 0
    reconnects: int = 0
    bad_frames: int = 0
    wrong_devices: int = 0  # handshakes refused: another model or another device
    early_statuses: int = 0  # status frames before the handshake, not taken
    max_in_flight: int = 0  # the most commands unanswered at once
    window_waits: int = 0  # sends held back by the send window
    passes: int = 0  # passes of the I/O loop (it waits for input between them)


class CouchDriver:
    def __init__(self, port: str, baud: int = 115200, ack_timeout_s: float = 0.15,
                 retries: int = 8, heartbeat_s: float = 0.1, link_timeout_s: float = 0.5,
                 status_rate_hz: int | None = None,
                 on_status: Callable[[Status], None] | None = None,
                 on_state: Callable[[LinkState, str], None] | None = None,
                 model: str | None = None, device_id: str | None = None,
                 wrong_device_retry_s: float = 1.0,
                 realtime: RealtimeRequest | None = None) -> None:
        """``model``: the couch model this host drives; a device of another model is refused.
        ``device_id``: the device to take; None takes the first that answers, and from then
        on only that one (after a reconnect, another device on the same port, as a pty
        number reused or a swapped cable, is refused rather than taken for this couch).
        A refused device is asked again every ``wrong_device_retry_s``. ``realtime``: the
        scheduling of the I/O thread and of the process's other threads (they share the
        interpreter lock: one of them under the default policy would hold the I/O thread
        up whenever the machine is busy); None keeps the default policy.
        ``realtime_policy`` says what it got once the thread runs."""
        self.port, self.baud = port, baud
        self.model, self.device_id = model, device_id
        self.wrong_device_retry_s = wrong_device_retry_s
        self._refused: str | None = None  # why the device on the line was refused
        self._reopen_at = 0.0
        self.ack_timeout_s, self.retries = ack_timeout_s, retries
        self.heartbeat_s, self.link_timeout_s = heartbeat_s, link_timeout_s
        # Checked here (EncodeError), not in the I/O thread after each handshake.
        self._status_rate = None if status_rate_hz is None else status_rate_payload(status_rate_hz)
        self.status_rate_hz = status_rate_hz
        self.on_status, self.on_state = on_status, on_state
        self.state = LinkState.CONNECTING
        self.reason = 'starting'
        self.identity: HelloAck | None = None
        self.latest: Status | None = None
        self.stats = DriverStats()
        self._seq = int(time.monotonic_ns() & 0xFFFF)
        self._lock = threading.Lock()
        self._queue: deque[Command] = deque()
        self._inflight: dict[int, Command] = {}
        self._serial: serial.SerialBase | None = None
        self._decoder = Decoder()
        self._running = False
        self._thread: threading.Thread | None = None
        self._last_rx = 0.0
        self._last_hb = 0.0
        self._trouble: deque[float] = deque()  # times of retries and bad frames
        self._hello: Command | None = None
        # The I/O thread blocks in select() on the port and on a pipe that command() writes
        # to: it wakes for bytes from the device or a queued command, not on a poll. The
        # pipe lives from start() to close().
        self._wake_r = self._wake_w = -1
        self.realtime_request = realtime
        self.realtime_policy: RealtimePolicy | None = None

    # -- public
    def start(self) -> None:
        self._running = True
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._thread = threading.Thread(target=self._loop, name='couch-driver', daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._close_port('closed')
        if self._wake_w >= 0 and (self._thread is None or not self._thread.is_alive()):
            # (A thread that did not stop in time may still wait on the pipe: it stays.)
            os.close(self._wake_r)
            os.close(self._wake_w)
            self._wake_r = self._wake_w = -1

    def command(self, ftype: T, payload: bytes = b'') -> Command:
        """Queue a command (ESTOP goes first); returns at once.

        Raises:
            FrameError: a payload that does not fit a frame (nothing is queued).
        """
        with self._lock:
            seq = (self._seq + 1) & 0xFFFF
            frame = Frame(int(ftype), seq, payload)
            cmd = Command(frame, encode(frame))
            self._seq = seq
            if ftype is T.ESTOP:
                self._queue.appendleft(cmd)
            else:
                self._queue.append(cmd)
        self._wake()
        return cmd

    def wait_connected(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.state in (LinkState.CONNECTED, LinkState.DEGRADED):
                return True
            time.sleep(0.01)
        return False

    # -- internals
    def _wake(self) -> None:
        """Wake the I/O thread out of its wait (a byte on the wake pipe)."""
        try:
            os.write(self._wake_w, b'.')
        except (BlockingIOError, OSError):
            pass  # the pipe is full (the thread is awake anyway), or not started or closed

    def _wait_for_input(self, ser: serial.SerialBase, timeout_s: float) -> None:
        """Block until the port has bytes, a command is queued or ``timeout_s`` passes.

        Ports without a file descriptor (some pyserial URLs) are polled every 0.5 ms.
        """
        try:
            fd = ser.fileno()
        except (AttributeError, ValueError, OSError, serial.SerialException):
            time.sleep(min(timeout_s, 0.0005))
            return
        ready, _, _ = select.select([fd, self._wake_r], [], [], timeout_s)
        if self._wake_r in ready:
            try:
                while os.read(self._wake_r, 4096):
                    pass
            except BlockingIOError:
                pass

    def _set_state(self, state: LinkState, reason: str) -> None:
        if state is not self.state or reason != self.reason:
            self.state, self.reason = state, reason
            if self.on_state is not None:
                self.on_state(state, reason)

    def _open_port(self) -> bool:
        try:
            self._serial = serial.serial_for_url(self.port, baudrate=self.baud, timeout=0,
                                                 write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as err:
            self._set_state(LinkState.LOST, f'cannot open {self.port}: {err}')
            return False
        self._decoder = Decoder()
        self._last_rx = time.monotonic()
        self._set_state(LinkState.CONNECTING, f'{self.port} open, handshake')
        self.identity = None
        self._hello = self.command(T.HELLO, bytes([PROTOCOL_VERSION]) + b'couch_bridge')
        return True

    def _close_port(self, reason: str) -> None:
        if self._serial is not None:
            try:
                self._serial.close()
            except (serial.SerialException, OSError):
                pass
            self._serial = None
        with self._lock:
            for cmd in list(self._inflight.values()):
                cmd.outcome = 'lost'
                cmd.done.set()
            self._inflight.clear()
        if self._running:
            self._set_state(LinkState.LOST, reason)

    def _write(self, data: bytes) -> None:
        assert self._serial is not None
        self._serial.write(data)

    def _loop(self) -> None:
        if self.realtime_request is not None:
            self.realtime_policy = make_process_realtime(self.realtime_request)
        while self._running:
            if self._serial is None:
                if time.monotonic() < self._reopen_at:
                    time.sleep(0.05)
                    continue
                if not self._open_port():
                    time.sleep(0.2)
                    continue
                self.stats.reconnects += 1 if self.stats.statuses else 0
            try:
                self._service()
                if self._refused is not None:
                    reason, self._refused = self._refused, None
                    self._reopen_at = time.monotonic() + self.wrong_device_retry_s
                    self._close_port(reason)
                    # Counted once the link says why: a caller that sees the count sees
                    # the refusal's state too, not the handshake's.
                    self.stats.wrong_devices += 1
            except (serial.SerialException, OSError) as err:
                self._close_port(f'port error: {err}')
                time.sleep(0.1)

    def _idle_wait_s(self, now: float) -> float:
        """How long the I/O thread may wait for input: until the next retry or heartbeat
        is due, at most 5 ms (the link-state checks below then run at least 200 times a
        second)."""
        wait = 0.005
        if self.identity is not None:
            wait = min(wait, self._last_hb + self.heartbeat_s - now)
        for cmd in list(self._inflight.values()):
            wait = min(wait, cmd.sent_at + self.ack_timeout_s - now)
        return max(wait, 0.0)

    def _service(self) -> None:
        ser = self._serial
        assert ser is not None
        now = time.monotonic()
        self.stats.passes += 1
        # Send: retries (the oldest commands first), then queued commands (ESTOP first,
        # three times) within the send window, then the heartbeat.
        for seq, cmd in list(self._inflight.items()):
            if now - cmd.sent_at >= self.ack_timeout_s:
                if cmd.tries > self.retries:
                    cmd.outcome = 'timeout'
                    self.stats.timeouts += 1
                    cmd.done.set()
                    del self._inflight[seq]
                    continue
                self._write(cmd.data)
                cmd.tries += 1
                cmd.sent_at = now
                self.stats.retries += 1
                self._trouble.append(now)
        with self._lock:
            queued = list(self._queue)
            self._queue.clear()
        held = []
        for cmd in queued:
            if cmd.frame.type != T.HELLO and self.identity is None:
                held.append(cmd)  # no commands before the handshake: keep it for later
                continue
            if cmd.frame.type != T.ESTOP and not self._in_window(cmd.frame.seq):
                held.append(cmd)  # PROTOCOL.md, Sequence numbers: wait for older answers
                self.stats.window_waits += 1
                continue
            data = cmd.data
            self._write(data * 3 if cmd.frame.type == T.ESTOP else data)
            cmd.tries, cmd.sent_at = 1, now
            self.stats.sent += 1
            self._inflight[cmd.frame.seq] = cmd
            self.stats.max_in_flight = max(self.stats.max_in_flight, len(self._inflight))
        if held:
            with self._lock:  # ahead of what was queued meanwhile, in their order
                self._queue.extendleft(reversed(held))
        if self.identity is not None and now - self._last_hb >= self.heartbeat_s:
            self._write(encode(Frame(int(T.HEARTBEAT), 0)))
            self._last_hb = now
        # Receive.
        # serial_for_url's stub returns SerialBase, which lacks in_waiting; every port class has it.
        waiting = ser.in_waiting  # type: ignore[attr-defined]
        data = ser.read(waiting or 1)
        if data:
            bad_before = self._decoder.stats.bad_crc + self._decoder.stats.bad_header
            for frame in self._decoder.feed(data):
                self._last_rx = now
                self._on_frame(frame, now)
            bad = self._decoder.stats.bad_crc + self._decoder.stats.bad_header - bad_before
            if bad:
                self.stats.bad_frames += bad
                self._trouble.extend([now] * bad)
        else:
            self._wait_for_input(ser, self._idle_wait_s(now))
        # Link state.
        while self._trouble and now - self._trouble[0] > 1.0:
            self._trouble.popleft()
        silence = now - self._last_rx
        if silence > self.link_timeout_s:
            self._close_port(f'nothing valid from the device for {silence:.2f} s')
            return
        if self.identity is not None:
            rate_hz = self.status_rate_hz or self.identity.status_rate_hz
            late = self.latest is None or silence > max(10.0 / max(rate_hz, 1), 0.1)
            if self._trouble or late:
                what = 'retries or corrupted frames in the last second' if self._trouble \
                    else 'status stream late'
                self._set_state(LinkState.DEGRADED, what)
            else:
                self._set_state(LinkState.CONNECTED, f'{self.identity.identity} on {self.port}')

    def _in_window(self, seq: int) -> bool:
        """Whether a command numbered ``seq`` may go now: fewer than SEND_WINDOW numbers
        beyond every unanswered command (modulo 2¹⁶)."""
        return all(((seq - older) & 0xFFFF) < SEND_WINDOW for older in self._inflight)

    def _wrong_device(self, hello: HelloAck) -> str | None:
        """Why the device that answered the handshake is not this host's couch, or None."""
        if self.model is not None and hello.model != self.model:
            return (f'the device on {self.port} is a {hello.model!r} couch ({hello.identity}), '
                    f'this host drives a {self.model!r} couch')
        if self.device_id is not None and hello.device_id != self.device_id:
            return (f'another device answered on {self.port}: {hello.device_id!r} '
                    f'({hello.identity}), this host drives {self.device_id!r}')
        return None

    def _on_frame(self, frame: Frame, now: float) -> None:
        try:
            ftype = T(frame.type)
        except ValueError:
            return
        if ftype is T.STATUS:
            if self.identity is None:
                # Not from a device this host has accepted (yet): nothing it says is taken.
                self.stats.early_statuses += 1
                return
            try:
                self.latest = Status.unpack(frame.payload)
            except PayloadError:
                self.stats.bad_frames += 1
                return
            self.stats.statuses += 1
            if self.on_status is not None:
                self.on_status(self.latest)
            return
        if ftype in (T.ACK, T.NACK, T.HELLO_ACK):
            cmd = self._inflight.pop(frame.seq, None)
            if cmd is None:
                return  # an answer to a retry already answered
            if ftype is T.NACK:
                try:
                    _, reason, text = unpack_nack(frame.payload)
                    cmd.outcome = f'nack: {reason.name.lower()}: {text}'
                except (PayloadError, ValueError):
                    cmd.outcome = 'nack'
                self.stats.nacks += 1
            else:
                cmd.outcome = 'ack'
                self.stats.acks += 1
                if ftype is T.HELLO_ACK:
                    try:
                        hello = HelloAck.unpack(frame.payload)
                    except PayloadError:
                        cmd.outcome = 'nack: bad HELLO_ACK'
                    else:
                        wrong = self._wrong_device(hello)
                        if wrong is not None:
                            cmd.outcome = f'refused: {wrong}'
                            self._refused = wrong
                        else:
                            self.identity = hello
                            self.device_id = hello.device_id
                            if self._status_rate is not None:
                                self.command(T.STATUS_RATE, self._status_rate)
            cmd.answered_at = now
            cmd.done.set()
