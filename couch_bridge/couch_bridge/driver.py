"""The host side of the protocol on a port: :class:`CouchDriver`.

The link logic (commands, retries, e-stop priority, handshake, heartbeat, link state,
reconnection) is :class:`couch_bridge.link.LinkProtocol`, pure code given bytes and time. The
driver owns what the core may not: the port (a :class:`Transport`; by default pyserial's
``serial_for_url``, so ``port`` is a device path such as ``/dev/ttyUSB0``, a pty path, or any
pyserial URL, and the same code runs against real hardware and the mock device), the clock
and one I/O thread. Each pass of that thread reads what the port holds, hands it to the core
with the time, writes what the core returns, and then waits in ``select()`` on the port and
on a wake pipe that :meth:`CouchDriver.command` writes to, until the core's next retry or
heartbeat is due (at most 5 ms): it wakes for bytes from the device or a queued command, not
on a poll. After a loss it opens the port again when the core says so, by itself.
"""

from __future__ import annotations

import os
import select
import threading
import time
from collections.abc import Callable
from typing import Protocol, cast

import serial

from couch_bridge.framing import Frame
from couch_bridge.link import Command as LinkCommand
from couch_bridge.link import (
    LinkProtocol,
    LinkSettings,
    LinkState,
    LinkStats,
    Outcome,
    Result,
    StateChanged,
    StatusReceived,
)
from couch_bridge.messages import HelloAck, Status, T
from couch_interfaces.realtime import RealtimePolicy, RealtimeRequest, make_process_realtime

__all__ = ['Command', 'CouchDriver', 'LinkState', 'LinkStats', 'Outcome', 'Result', 'Transport',
           'open_serial']

#: A port without a file descriptor (some pyserial URLs) is polled this often, s.
NO_FD_POLL_S = 0.0005


class Transport(Protocol):
    """What the driver needs of a port; pyserial's ports satisfy it.

    ``read`` must not block (pyserial: ``timeout=0``); ``fileno`` may raise (``OSError``,
    ``ValueError``) for a port without a file descriptor, which is then polled. Failures are
    ``OSError`` (pyserial's ``SerialException`` is one).
    """

    @property
    def in_waiting(self) -> int: ...

    def read(self, size: int = 1, /) -> bytes: ...

    def write(self, data: bytes, /) -> int | None: ...

    def fileno(self) -> int: ...

    def close(self) -> None: ...


def open_serial(url: str, baud: int) -> Transport:
    """Open ``url`` (a device path or any pyserial URL) non-blocking, with writes that give
    up after 1 s.

    Raises:
        serial.SerialException: the port does not open (an ``OSError``).
        ValueError: a setting pyserial refuses.
    """
    port = serial.serial_for_url(url, baudrate=baud, timeout=0, write_timeout=1.0)
    # serial_for_url's stub says SerialBase, which lacks in_waiting; every port class it
    # returns (posix Serial, loop://, socket://, ...) has it.
    return cast(Transport, port)


class Command:
    """A command given to the driver: its frame at once, its result once the device answered
    or the link gave up on it; :meth:`wait` for it from any thread."""

    def __init__(self, command: LinkCommand, lock: threading.RLock) -> None:
        """``command`` as the link made it; ``lock``: the one its link is called under (so
        that a callback is never added while the I/O thread ends the command)."""
        self._command = command
        self._lock = lock
        self._done = threading.Event()
        with lock:
            command.add_done_callback(lambda _: self._done.set())

    @property
    def frame(self) -> Frame:
        return self._command.frame

    @property
    def data(self) -> bytes:
        """The frame's bytes on the line."""
        return self._command.data

    @property
    def tries(self) -> int:
        return self._command.tries

    @property
    def sent_at_s(self) -> float | None:
        """When it last went (the driver's ``time.monotonic()``), None before."""
        return self._command.sent_at_s

    @property
    def answered_at_s(self) -> float | None:
        """When its answer was read (``time.monotonic()``), None without an answer."""
        return self._command.answered_at_s

    @property
    def result(self) -> Result | None:
        return self._command.result

    @property
    def outcome(self) -> Outcome | None:
        return self._command.outcome

    @property
    def ok(self) -> bool:
        return self._command.ok

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout_s: float | None = None) -> Outcome | None:
        """Block until the command ended, at most ``timeout_s``; its outcome, None if it has
        not ended."""
        self._done.wait(timeout_s)
        return self._command.outcome

    def add_done_callback(self, callback: Callable[[Command], None]) -> None:
        """Call ``callback(command)`` once the command ended (at once if it has), in the
        driver's I/O thread: it must be short, and may queue commands."""
        with self._lock:
            self._command.add_done_callback(lambda _: callback(self))


class CouchDriver:
    """The host's end of the link: one I/O thread over a :class:`Transport`.

    Args:
        port: the device path or pyserial URL to open (and the port's name in reasons).
        baud: the line rate.
        ack_timeout_s, retries, heartbeat_s, link_timeout_s, status_rate_hz,
            wrong_device_retry_s: the link's settings (:class:`couch_bridge.link.LinkSettings`).
        on_status: told each status taken, in the I/O thread.
        on_state: told each change of the link's state and reason, in the I/O thread.
        model: the couch model this host drives; a device of another model is refused.
        device_id: the device to take; None takes the first that answers, and from then on
            only that one (after a reconnect, another device on the same port, as a pty
            number reused or a swapped cable, is refused rather than taken for this couch).
            A refused device is asked again every ``wrong_device_retry_s``.
        realtime: the scheduling of the I/O thread and of the process's other threads (they
            share the interpreter lock: one of them under the default policy would hold the
            I/O thread up whenever the machine is busy); None keeps the default policy.
            ``realtime_policy`` says what it got once the thread runs.
        open_transport: opens the port, at the start and after each loss; by default
            :func:`open_serial` of ``port`` at ``baud``. It raises ``OSError`` or
            ``ValueError`` when the port does not open.

    Raises:
        SettingError: a link setting out of range.
        EncodeError: a status rate the protocol cannot carry.
    """

    def __init__(self, port: str, baud: int = 115200, ack_timeout_s: float = 0.15,
                 retries: int = 8, heartbeat_s: float = 0.1, link_timeout_s: float = 0.5,
                 status_rate_hz: int | None = None,
                 on_status: Callable[[Status], None] | None = None,
                 on_state: Callable[[LinkState, str], None] | None = None,
                 model: str | None = None, device_id: str | None = None,
                 wrong_device_retry_s: float = 1.0,
                 realtime: RealtimeRequest | None = None, *,
                 open_transport: Callable[[], Transport] | None = None) -> None:
        self.port, self.baud = port, baud
        self.settings = LinkSettings(
            port=port, ack_timeout_s=ack_timeout_s, retries=retries, heartbeat_s=heartbeat_s,
            link_timeout_s=link_timeout_s, status_rate_hz=status_rate_hz, model=model,
            device_id=device_id, wrong_device_retry_s=wrong_device_retry_s)
        self.on_status, self.on_state = on_status, on_state
        self.realtime_request = realtime
        self.realtime_policy: RealtimePolicy | None = None
        self._open_transport = open_transport or (lambda: open_serial(port, baud))
        # The core is not thread-safe: every call into it holds this lock (reentrant: a
        # command's done callback may queue another command).
        self._lock = threading.RLock()
        self._link = LinkProtocol(self.settings, first_seq=time.monotonic_ns() & 0xFFFF)
        self._port: Transport | None = None
        self._running = False
        self._thread: threading.Thread | None = None
        # The pipe that wakes the I/O thread out of select(), from start() to close().
        self._wake_r = self._wake_w = -1

    # -- the link's state (read from any thread)
    @property
    def link(self) -> LinkProtocol:
        """The link protocol the driver runs (read it only while the driver is not started,
        or has closed)."""
        return self._link

    @property
    def state(self) -> LinkState:
        return self._link.state

    @property
    def reason(self) -> str:
        return self._link.reason

    @property
    def identity(self) -> HelloAck | None:
        """The device's HELLO_ACK of the present handshake (None before it, and after a loss
        until the next)."""
        return self._link.identity

    @property
    def latest(self) -> Status | None:
        return self._link.latest

    @property
    def device_id(self) -> str | None:
        """The device taken (or asked for), None before the first handshake."""
        return self._link.device_id

    @property
    def stats(self) -> LinkStats:
        return self._link.stats

    # -- public
    def start(self) -> None:
        self._running = True
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._thread = threading.Thread(target=self._loop, name='couch-driver', daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the I/O thread and close the port; commands not answered end LOST."""
        self._running = False
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._close_port()
        with self._lock:
            self._link.close()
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
            command = Command(self._link.command(ftype, payload), self._lock)
        self._wake()
        return command

    def wait_connected(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.state in (LinkState.CONNECTED, LinkState.DEGRADED):
                return True
            time.sleep(0.01)
        return False

    # -- the I/O thread
    def _wake(self) -> None:
        """Wake the I/O thread out of its wait (a byte on the wake pipe)."""
        try:
            os.write(self._wake_w, b'.')
        except OSError:
            pass  # the pipe is full (the thread is awake anyway), or not started or closed

    def _wait(self, fds: list[int], timeout_s: float) -> None:
        """Block until one of ``fds`` or the wake pipe is readable, at most ``timeout_s``."""
        ready, _, _ = select.select([*fds, self._wake_r], [], [], timeout_s)
        if self._wake_r in ready:
            try:
                while os.read(self._wake_r, 4096):
                    pass
            except BlockingIOError:
                pass

    def _wait_for_input(self, port: Transport, timeout_s: float) -> None:
        """Block until the port has bytes, a command is queued or ``timeout_s`` passes.

        Ports without a file descriptor (some pyserial URLs) are polled every 0.5 ms.
        """
        try:
            fd = port.fileno()
        except (AttributeError, ValueError, OSError):
            time.sleep(min(timeout_s, NO_FD_POLL_S))
            return
        self._wait([fd], timeout_s)

    def _dispatch(self) -> None:
        """Tell the callers what the core reported: statuses and state changes, in order,
        outside the lock (a callback may take long, or queue commands)."""
        with self._lock:
            events = self._link.take_events()
        for event in events:
            if isinstance(event, StatusReceived):
                if self.on_status is not None:
                    self.on_status(event.status)
            elif isinstance(event, StateChanged) and self.on_state is not None:
                self.on_state(event.state, event.reason)

    def _close_port(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except OSError:
                pass

    def _open_port(self) -> None:
        with self._lock:
            delay_s = self._link.reopen_in_s(time.monotonic())
        if delay_s > 0.0:
            self._wait([], delay_s)  # close() ends the wait at once
            return
        try:
            port = self._open_transport()
        except (OSError, ValueError) as err:  # serial.SerialException is an OSError
            with self._lock:
                self._link.open_failed(str(err), time.monotonic())
        else:
            self._port = port
            with self._lock:
                self._link.port_opened(time.monotonic())
        self._dispatch()

    def _loop(self) -> None:
        if self.realtime_request is not None:
            self.realtime_policy = make_process_realtime(self.realtime_request)
        while self._running:
            port = self._port
            if port is None:
                self._open_port()
                continue
            try:
                self._pass(port)
            except OSError as err:  # serial.SerialException is an OSError
                with self._lock:
                    self._link.port_failed(str(err), time.monotonic())
                self._dispatch()
            if not self._link.port_open:
                self._close_port()

    def _pass(self, port: Transport) -> None:
        """Read what the port holds, tell the core, write what it returns; wait for input
        when nothing came."""
        now_s = time.monotonic()
        data = port.read(port.in_waiting or 1)
        with self._lock:
            if data:
                self._link.receive(data, now_s)
            out = self._link.poll(now_s)
            wait_s = self._link.wait_s(now_s)
        if out:
            port.write(out)
        self._dispatch()
        if not data and self._link.port_open:
            self._wait_for_input(port, wait_s)
