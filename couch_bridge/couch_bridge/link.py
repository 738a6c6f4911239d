"""The host side of the link protocol, given bytes and time: :class:`LinkProtocol`.

Pure code: no I/O, no threads, no clock. The caller (``couch_bridge.driver.CouchDriver``, or a
test) owns the port and the clock: it says when the port opened or failed, hands over the
bytes it read with the time it read them (:meth:`LinkProtocol.receive`), and writes what
:meth:`LinkProtocol.poll` returns. What the core does with them (``couch_bridge/PROTOCOL.md``):

- Commands are framed when they are queued (:meth:`LinkProtocol.command`), with the next
  sequence number, and retried with the same number every ``ack_timeout_s`` until answered;
  after ``retries`` retries they end in :attr:`Outcome.TIMEOUT`. ESTOP jumps the queue and
  goes three times; no command goes before the handshake, nor (but ESTOP) ``SEND_WINDOW`` or
  more numbers beyond an unanswered one.
- Each opening of the port starts a handshake (HELLO); a HELLO_ACK from a device of another
  model, or, once a device was taken, from another device, is refused: the core drops the
  port and asks again ``wrong_device_retry_s`` later. With ``status_rate_hz``, every accepted
  handshake is followed by STATUS_RATE. A heartbeat goes every ``heartbeat_s`` after it.
- The link state is ``connecting`` (port open, handshake), ``connected``, ``degraded``
  (retries or corrupted frames within the last second, or the status stream late) or
  ``lost`` (nothing valid for ``link_timeout_s``, a port error, a refused device); a lost
  link ends the commands in flight (:attr:`Outcome.LOST`) and the caller opens the port
  again when :meth:`LinkProtocol.reopen_in_s` says so.

What the caller must pass on, state changes and statuses, comes out of
:meth:`LinkProtocol.take_events`; a command's end is told to its done callbacks.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from couch_bridge.errors import PayloadError, SettingError
from couch_bridge.framing import SEND_WINDOW, Decoder, Frame, encode
from couch_bridge.messages import (
    PROTOCOL_VERSION,
    HelloAck,
    Nack,
    Status,
    T,
    check_uint,
    status_rate_payload,
    unpack_nack,
)

#: What HELLO carries: the protocol version this host speaks, then its name.
HELLO_PAYLOAD = bytes([PROTOCOL_VERSION]) + b'couch_bridge'
#: The host's heartbeat on the line (it carries no sequence number of its own: 0).
HEARTBEAT_BYTES = encode(Frame(int(T.HEARTBEAT), 0))
#: How many times ESTOP goes on its first send (its retries go once each).
ESTOP_COPIES = 3
#: Retries and corrupted frames this recent keep the link degraded, s.
TROUBLE_WINDOW_S = 1.0
#: The status stream is late after this many of its periods without a frame, and at the
#: earliest after ``LATE_MIN_S``.
LATE_PERIODS = 10.0
LATE_MIN_S = 0.1
#: The longest the caller may wait for input between polls, s: the link-state checks then
#: run at least 200 times a second.
MAX_WAIT_S = 0.005
#: After a port that would not open, and after a port error: the next opening, s later.
OPEN_RETRY_S = 0.2
PORT_ERROR_RETRY_S = 0.1


class LinkState(enum.Enum):
    """The state of the link to the device."""

    CONNECTING = 'connecting'
    CONNECTED = 'connected'
    DEGRADED = 'degraded'
    LOST = 'lost'


class Outcome(enum.Enum):
    """How a command ended."""

    ACK = 'ack'  # acknowledged (HELLO: a HELLO_ACK this host took)
    NACK = 'nack'  # refused by the device (Result.reason and Result.text say why)
    REFUSED = 'refused'  # a HELLO answered by a device this host does not drive
    TIMEOUT = 'timeout'  # no answer to any of its tries
    LOST = 'lost'  # the link was lost, or the driver closed, before an answer


@dataclass(frozen=True)
class Result:
    """A command's outcome and, for a NACK or a refusal, why.

    ``str()`` gives the words the bridge reports: ``ack``, ``nack: out_of_limits: …``,
    ``refused: …``, ``timeout``, ``lost``.
    """

    outcome: Outcome
    reason: Nack | None = None  # NACK: the device's reason code (None: it did not decode)
    text: str = ''  # NACK: the device's words; REFUSED: why this host refused the device

    @property
    def ok(self) -> bool:
        return self.outcome is Outcome.ACK

    def __str__(self) -> str:
        if self.outcome is Outcome.NACK and self.reason is not None:
            return f'nack: {self.reason.name.lower()}: {self.text}'
        if self.text:
            return f'{self.outcome.value}: {self.text}'
        return self.outcome.value


@dataclass(eq=False)
class Command:
    """A command given to the link: its frame and bytes, its tries, and its result once it
    ended. Written only by the :class:`LinkProtocol` that made it."""

    frame: Frame
    data: bytes  # the frame's bytes on the line
    tries: int = 0  # how many times it went (ESTOP's three copies count as one)
    sent_at_s: float | None = None  # the time of its last try
    answered_at_s: float | None = None  # the time its answer was received
    result: Result | None = None
    _callbacks: list[Callable[[Command], None]] = field(default_factory=list, repr=False)

    @property
    def done(self) -> bool:
        return self.result is not None

    @property
    def outcome(self) -> Outcome | None:
        return None if self.result is None else self.result.outcome

    @property
    def ok(self) -> bool:
        return self.result is not None and self.result.ok

    def add_done_callback(self, callback: Callable[[Command], None]) -> None:
        """Call ``callback(command)`` when the command ends (at once if it has): from within
        the :class:`LinkProtocol` call that ends it."""
        if self.result is not None:
            callback(self)
        else:
            self._callbacks.append(callback)

    def _end(self, result: Result, answered_at_s: float | None = None) -> None:
        self.answered_at_s = answered_at_s
        self.result = result
        callbacks, self._callbacks = self._callbacks, []
        for callback in callbacks:
            callback(self)


@dataclass
class LinkStats:
    """Counts since the link was made."""

    sent: int = 0  # commands sent (their first try)
    retries: int = 0
    acks: int = 0
    nacks: int = 0
    timeouts: int = 0
    statuses: int = 0
    reconnects: int = 0  # openings of the port after a status stream had been taken
    bad_frames: int = 0  # corrupted frames, and status frames that did not decode
    wrong_devices: int = 0  # handshakes refused: another model or another device
    early_statuses: int = 0  # status frames before the handshake, not taken
    stray_answers: int = 0  # answers to no command in flight (a retry's second ACK, say)
    max_in_flight: int = 0  # the most commands unanswered at once
    window_waits: int = 0  # sends held back by the send window
    passes: int = 0  # polls (the driver polls once a pass of its I/O loop)


@dataclass(frozen=True)
class StateChanged:
    """The link's state and the reason for it changed."""

    state: LinkState
    reason: str


@dataclass(frozen=True)
class StatusReceived:
    """A status frame from the device this host took."""

    status: Status


LinkEvent = StateChanged | StatusReceived


def _check_time_s(value: float, name: str, *, zero: bool = False) -> float:
    """``value`` as a float, if it is a finite time > 0 s (>= 0 s with ``zero``).

    Raises:
        SettingError: not a number, not finite, or out of that range.
    """
    allowed = '>= 0 s' if zero else '> 0 s'
    msg = f'{name} = {value!r}: expected a finite time {allowed}'
    try:
        number = float(value)
    except (TypeError, ValueError) as err:
        raise SettingError(msg) from err
    if not math.isfinite(number) or number < 0.0 or (number == 0.0 and not zero):
        raise SettingError(msg)
    return number


@dataclass(frozen=True)
class LinkSettings:
    """How the host runs the link.

    Args:
        port: the port's name in the link's reasons (``/dev/ttyUSB0``).
        ack_timeout_s: the wait for an answer before a retry, s.
        retries: retries of an unanswered command before it times out.
        heartbeat_s: the host's heartbeat period, s.
        link_timeout_s: nothing valid from the device for this long loses the link, s.
        status_rate_hz: the status rate asked of the device after each handshake; None
            leaves the device's own.
        model: the couch model this host drives; a device of another model is refused.
        device_id: the device to take; None takes the first that answers, and from then on
            only that one.
        wrong_device_retry_s: a refused device is asked again this much later, s.

    Raises:
        SettingError: a time that is not finite and positive (``wrong_device_retry_s`` may
            be 0), a negative or non-integer retry count.
        EncodeError: a status rate the protocol cannot carry.
    """

    port: str = ''
    ack_timeout_s: float = 0.15
    retries: int = 8
    heartbeat_s: float = 0.1
    link_timeout_s: float = 0.5
    status_rate_hz: int | None = None
    model: str | None = None
    device_id: str | None = None
    wrong_device_retry_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ('ack_timeout_s', 'heartbeat_s', 'link_timeout_s'):
            object.__setattr__(self, name, _check_time_s(getattr(self, name), name))
        object.__setattr__(self, 'wrong_device_retry_s', _check_time_s(
            self.wrong_device_retry_s, 'wrong_device_retry_s', zero=True))
        if isinstance(self.retries, bool) or not isinstance(self.retries, int) or self.retries < 0:
            msg = f'retries = {self.retries!r}: expected an integer >= 0'
            raise SettingError(msg)
        if self.status_rate_hz is not None:
            status_rate_payload(self.status_rate_hz)  # EncodeError for a rate out of range

    @property
    def status_rate_payload(self) -> bytes | None:
        """STATUS_RATE's payload, None without a status rate of the host's."""
        return None if self.status_rate_hz is None else status_rate_payload(self.status_rate_hz)


class LinkProtocol:
    """The host's link logic: commands, retries, handshake, heartbeat, link state.

    Not thread-safe: one caller at a time (the driver holds a lock around each call).

    Args:
        settings: how the link runs.
        first_seq: the sequence number of the first command (0..65535; anything will do,
            PROTOCOL.md: a host starts anywhere).

    Raises:
        EncodeError: ``first_seq`` outside 0..65535.
    """

    def __init__(self, settings: LinkSettings, first_seq: int = 0) -> None:
        self.settings = settings
        self.state = LinkState.CONNECTING
        self.reason = 'starting'
        self.identity: HelloAck | None = None  # the accepted handshake of this opening
        self.latest: Status | None = None  # the last status taken (kept across openings)
        self.device_id = settings.device_id  # the device taken, once one was
        self.stats = LinkStats()
        self.port_open = False
        self._next_seq = check_uint(first_seq, 16, 'first sequence number')
        self._status_rate = settings.status_rate_payload
        self._queue: deque[Command] = deque()
        self._in_flight: dict[int, Command] = {}
        self._decoder = Decoder()
        self._last_rx_s = 0.0
        self._last_heartbeat_s: float | None = None  # None: due
        self._trouble: deque[float] = deque()  # times of retries and corrupted frames
        self._reopen_at_s: float | None = None  # None: at once
        self._events: list[LinkEvent] = []

    # -- what the caller asks
    @property
    def queued(self) -> tuple[Command, ...]:
        """The commands not sent yet, in the order they will go."""
        return tuple(self._queue)

    @property
    def in_flight(self) -> tuple[Command, ...]:
        """The commands sent and not answered yet, oldest first."""
        return tuple(self._in_flight.values())

    def command(self, ftype: T, payload: bytes = b'') -> Command:
        """Queue a command (ESTOP ahead of the others) under the next sequence number.

        Raises:
            FrameError: a payload that does not fit a frame (nothing is queued, and no
                sequence number is taken).
        """
        frame = Frame(int(ftype), self._next_seq, payload)
        command = Command(frame, encode(frame))
        self._next_seq = (self._next_seq + 1) & 0xFFFF
        if ftype is T.ESTOP:
            self._queue.appendleft(command)
        else:
            self._queue.append(command)
        return command

    def take_events(self) -> list[LinkEvent]:
        """The state changes and statuses since the last call, in their order."""
        events, self._events = self._events, []
        return events

    def reopen_in_s(self, now_s: float) -> float:
        """How long until the caller should open the port again, s (0: now)."""
        if self._reopen_at_s is None:
            return 0.0
        return max(self._reopen_at_s - now_s, 0.0)

    def wait_s(self, now_s: float) -> float:
        """How long the caller may wait for input before the next poll, s: until a retry or
        the heartbeat is due, at most ``MAX_WAIT_S``."""
        wait = MAX_WAIT_S
        if self.identity is not None:
            last = self._last_heartbeat_s
            wait = 0.0 if last is None else min(wait, last + self.settings.heartbeat_s - now_s)
        for command in self._in_flight.values():
            assert command.sent_at_s is not None  # set when it went
            wait = min(wait, command.sent_at_s + self.settings.ack_timeout_s - now_s)
        return max(wait, 0.0)

    # -- what the caller tells
    def port_opened(self, now_s: float) -> None:
        """The port is open: start the handshake (HELLO goes with the next poll)."""
        if self.stats.statuses:
            self.stats.reconnects += 1
        self.port_open = True
        self._reopen_at_s = None
        self._decoder = Decoder()
        self._last_rx_s = now_s
        self.identity = None
        self._set_state(LinkState.CONNECTING, f'{self.settings.port} open, handshake')
        self.command(T.HELLO, HELLO_PAYLOAD)

    def open_failed(self, error: str, now_s: float) -> None:
        """The port would not open (``error``: why): lost; try again ``OPEN_RETRY_S`` later."""
        self._reopen_at_s = now_s + OPEN_RETRY_S
        self._set_state(LinkState.LOST, f'cannot open {self.settings.port}: {error}')

    def port_failed(self, error: str, now_s: float) -> None:
        """Reading or writing the port failed (``error``: why): the link is lost; the caller
        closes the port and opens it again ``PORT_ERROR_RETRY_S`` later."""
        self._lose(f'port error: {error}', now_s + PORT_ERROR_RETRY_S)

    def close(self) -> None:
        """The host stops: every command not answered ends LOST; the state stays."""
        self.port_open = False
        for command in [*self._in_flight.values(), *self._queue]:
            command._end(Result(Outcome.LOST))
        self._in_flight.clear()
        self._queue.clear()

    def receive(self, data: bytes, now_s: float) -> None:
        """Bytes read from the port at ``now_s``, in any chunks: act on the frames that check.

        Nothing happens while the port is not open.
        """
        if not self.port_open:
            return
        stats = self._decoder.stats
        bad_before = stats.bad_crc + stats.bad_header
        refused: str | None = None
        for frame in self._decoder.feed(data):
            self._last_rx_s = now_s
            refused = self._on_frame(frame, now_s) or refused
        bad = stats.bad_crc + stats.bad_header - bad_before
        if bad:
            self.stats.bad_frames += bad
            self._trouble.extend([now_s] * bad)
        if refused is not None:
            self._lose(refused, now_s + self.settings.wrong_device_retry_s)
            # Counted once the link says why: a caller that sees the count sees the
            # refusal's state too, not the handshake's.
            self.stats.wrong_devices += 1

    def poll(self, now_s: float) -> bytes:
        """What to write now: retries (oldest first), queued commands (ESTOP first, three
        times) within the send window, the heartbeat; then check the link. Call it after
        :meth:`receive` of what was read at ``now_s``, and at least every :meth:`wait_s`.

        Returns:
            The bytes to write (empty while the port is not open).
        """
        if not self.port_open:
            return b''
        self.stats.passes += 1
        out = bytearray()
        self._retry(now_s, out)
        self._send_queued(now_s, out)
        if self.identity is not None and (self._last_heartbeat_s is None or
                                          now_s - self._last_heartbeat_s >= self.settings.heartbeat_s):
            out += HEARTBEAT_BYTES
            self._last_heartbeat_s = now_s
        self._check_link(now_s)
        return bytes(out)

    # -- internals
    def _set_state(self, state: LinkState, reason: str) -> None:
        if state is not self.state or reason != self.reason:
            self.state, self.reason = state, reason
            self._events.append(StateChanged(state, reason))

    def _lose(self, reason: str, reopen_at_s: float) -> None:
        """The link is lost: the port is to close, the commands in flight end LOST."""
        self.port_open = False
        self._reopen_at_s = reopen_at_s
        in_flight = list(self._in_flight.values())
        self._in_flight.clear()
        for command in in_flight:
            command._end(Result(Outcome.LOST))
        self._set_state(LinkState.LOST, reason)

    def _retry(self, now_s: float, out: bytearray) -> None:
        settings = self.settings
        for seq, command in list(self._in_flight.items()):
            assert command.sent_at_s is not None  # set when it went
            if now_s - command.sent_at_s < settings.ack_timeout_s:
                continue
            if command.tries > settings.retries:
                del self._in_flight[seq]
                self.stats.timeouts += 1
                command._end(Result(Outcome.TIMEOUT))
                continue
            out += command.data
            command.tries += 1
            command.sent_at_s = now_s
            self.stats.retries += 1
            self._trouble.append(now_s)

    def _send_queued(self, now_s: float, out: bytearray) -> None:
        held: list[Command] = []
        while self._queue:
            command = self._queue.popleft()
            ftype = command.frame.type
            if ftype != T.HELLO and self.identity is None:
                held.append(command)  # no commands before the handshake: keep it for later
                continue
            if ftype != T.ESTOP and not self._in_window(command.frame.seq):
                held.append(command)  # PROTOCOL.md, Sequence numbers: wait for older answers
                self.stats.window_waits += 1
                continue
            out += command.data * (ESTOP_COPIES if ftype == T.ESTOP else 1)
            command.tries, command.sent_at_s = 1, now_s
            self.stats.sent += 1
            self._in_flight[command.frame.seq] = command
            self.stats.max_in_flight = max(self.stats.max_in_flight, len(self._in_flight))
        self._queue.extend(held)

    def _in_window(self, seq: int) -> bool:
        """Whether a command numbered ``seq`` may go now: fewer than SEND_WINDOW numbers
        beyond every unanswered command (modulo 2¹⁶)."""
        return all(((seq - older) & 0xFFFF) < SEND_WINDOW for older in self._in_flight)

    def _check_link(self, now_s: float) -> None:
        while self._trouble and now_s - self._trouble[0] > TROUBLE_WINDOW_S:
            self._trouble.popleft()
        silence_s = now_s - self._last_rx_s
        if silence_s > self.settings.link_timeout_s:
            self._lose(f'nothing valid from the device for {silence_s:.2f} s', now_s)
            return
        if self.identity is None:
            return
        rate_hz = self.settings.status_rate_hz or self.identity.status_rate_hz
        late = self.latest is None or silence_s > max(LATE_PERIODS / max(rate_hz, 1), LATE_MIN_S)
        if self._trouble:
            self._set_state(LinkState.DEGRADED, 'retries or corrupted frames in the last second')
        elif late:
            self._set_state(LinkState.DEGRADED, 'status stream late')
        else:
            self._set_state(LinkState.CONNECTED, f'{self.identity.identity} on {self.settings.port}')

    def _wrong_device(self, hello: HelloAck) -> str | None:
        """Why the device that answered the handshake is not this host's couch, or None."""
        settings = self.settings
        if settings.model is not None and hello.model != settings.model:
            return (f'the device on {settings.port} is a {hello.model!r} couch ({hello.identity}), '
                    f'this host drives a {settings.model!r} couch')
        if self.device_id is not None and hello.device_id != self.device_id:
            return (f'another device answered on {settings.port}: {hello.device_id!r} '
                    f'({hello.identity}), this host drives {self.device_id!r}')
        return None

    def _on_frame(self, frame: Frame, now_s: float) -> str | None:
        """Act on one frame from the device; why the device is refused, if it is."""
        try:
            ftype = T(frame.type)
        except ValueError:
            return None
        if ftype is T.STATUS:
            self._on_status(frame)
        elif ftype in (T.ACK, T.NACK, T.HELLO_ACK):
            command = self._in_flight.pop(frame.seq, None)
            if command is None:
                self.stats.stray_answers += 1  # an answer to a retry already answered
                return None
            return self._on_answer(ftype, frame, command, now_s)
        return None

    def _on_status(self, frame: Frame) -> None:
        if self.identity is None:
            # Not from a device this host has accepted (yet): nothing it says is taken.
            self.stats.early_statuses += 1
            return
        try:
            status = Status.unpack(frame.payload)
        except PayloadError:
            self.stats.bad_frames += 1
            return
        self.latest = status
        self.stats.statuses += 1
        self._events.append(StatusReceived(status))

    def _on_answer(self, ftype: T, frame: Frame, command: Command, now_s: float) -> str | None:
        refused: str | None = None
        if ftype is T.NACK:
            self.stats.nacks += 1
            try:
                _, reason, text = unpack_nack(frame.payload)
            except PayloadError:
                result = Result(Outcome.NACK)
            else:
                result = Result(Outcome.NACK, reason, text)
        else:
            self.stats.acks += 1
            result = Result(Outcome.ACK)
            if ftype is T.HELLO_ACK:
                result, refused = self._on_hello(frame)
        command._end(result, now_s)
        return refused

    def _on_hello(self, frame: Frame) -> tuple[Result, str | None]:
        try:
            hello = HelloAck.unpack(frame.payload)
        except PayloadError:
            return Result(Outcome.NACK, text='bad HELLO_ACK'), None
        wrong = self._wrong_device(hello)
        if wrong is not None:
            return Result(Outcome.REFUSED, text=wrong), wrong
        self.identity = hello
        self.device_id = hello.device_id
        if self._status_rate is not None:
            self.command(T.STATUS_RATE, self._status_rate)
        return Result(Outcome.ACK), None
