"""The device side of the protocol: what a couch controller does with the frames it gets.

:class:`CouchDevice` is the protocol engine of ``couch_mock_device``, without I/O: bytes from
the host go in (``receive``), its answers and status frames come out (``outgoing``), and it
drives a ``couch_sim`` plant. It executes each command at most once (the last 64 sequence
numbers are remembered; a repeat is acknowledged again, not executed), acts on ESTOP as soon
as its frame checks, answers everything before HELLO with NACK 3, stops the couch when the
host falls silent for ``host_timeout_s``, and sends STATUS at the configured rate and a
HEARTBEAT every 100 ms. It never dies on what it encodes: its configuration is checked
against the protocol's fields when it is made, and a status it cannot encode (a plant state
beyond an int32 of µ units, or NaN) is not sent, but counted in ``encode_errors`` with the
reason in ``last_encode_error``; the host then sees the status stream late.

**Time.** The device steps its plant itself (``advance``): the plant's step ``k`` is at
``k × step_s`` of the device's time (the ``now_s`` of ``receive`` and ``tick``, seconds since
the device started). Before anything reads or changes the plant at ``now_s`` — a command
executed, a status built — the plant is stepped through the time up to ``now_s`` (at most
``max_catch_up_s`` at once), and a status carries the time of the plant's last step, the
time its positions belong to. A real drive does the same: its servo loop and its encoders
run on their own hardware, so the axes go on moving while the communication firmware is
held up, and a status reads the encoders and the clock together. Issue 31: the mock device's
loop, held up 0.3 s, sent its first status after the hold-up stamped with the present time
but with the positions of before it (its loop abandoned the pacer's wait when the host's
bytes came, and so had not stepped), and the host saw a couch move 5.7 mm in 2.7 ms.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from couch_bridge.errors import PayloadError
from couch_bridge.framing import REMEMBERED_SEQS, Decoder, Frame, encode
from couch_bridge.messages import (
    COMMANDS,
    FAULT_HEARTBEAT,
    PROTOCOL_VERSION,
    DeviceState,
    HelloAck,
    Nack,
    Status,
    T,
    ack,
    joints_from,
    nack,
    pose_from,
    status_rate_from,
    status_rate_payload,
)
from couch_sim.errors import CommandError, SimError
from couch_sim.plant.core import Plant, PlantMode

HEARTBEAT_PERIOD_S = 0.1
#: The longest stretch of time the plant is stepped through in one call, s: a hold-up of the
#: device's loop (a busy machine, SIGSTOP) is caught up in one go (1 s of the hexapod's 1 kHz
#: plant takes about 1.5 ms), and a clock that leaps far ahead cannot keep the loop stepping.
#: Beyond it the plant's time lags the device's, and the statuses say so in their stamps.
MAX_CATCH_UP_S = 1.0
_URGENT = {int(T.ACK), int(T.NACK), int(T.HELLO_ACK)}  # the type byte of an encoded frame


class CouchDevice:
    def __init__(self, plant: Plant, device_id: str = 'couch-mock-1', status_rate_hz: int = 100,
                 host_timeout_s: float = 0.5, max_catch_up_s: float = MAX_CATCH_UP_S) -> None:
        """Raises: EncodeError: a status rate outside 1..1000 Hz, or an identity (model and
        ``device_id``) too long for HELLO_ACK."""
        status_rate_payload(status_rate_hz)
        self.plant = plant
        self.max_catch_up_steps = max(1, int(max_catch_up_s / plant.params.step_s))
        self.device_id = device_id
        self.status_rate_hz = status_rate_hz
        self.host_timeout_s = host_timeout_s
        self.decoder = Decoder()
        self._out: deque[bytes] = deque()
        self.greeted = False
        self.state = DeviceState.DISABLED
        self.faults = 0
        self.executed: deque[int] = deque(maxlen=REMEMBERED_SEQS)
        self.executed_counts: dict[int, int] = {}  # per sequence number, for tests
        self.last_host_s: float | None = None
        self._next_status_s = 0.0
        self._status_step: int | None = None  # the plant step of the last status built
        self._next_heartbeat_s = 0.0
        self._own_seq = 0
        self.encode_errors = 0
        self.last_encode_error = ''
        self._hello_ack()  # refuses an identity that does not fit, now rather than on HELLO
        # Called with (seq, type, payload) of each executed command, for logs and tests.
        self.on_execute: Callable[[int, T, bytes], object] | None = None

    # -- output
    def _send(self, ftype: T, payload: bytes = b'', seq: int | None = None) -> None:
        if seq is None:
            self._own_seq = (self._own_seq + 1) & 0xFFFF
            seq = self._own_seq
        self._out.append(encode(Frame(int(ftype), seq, payload)))

    def outgoing(self) -> bytes:
        data = b''.join(self._out)
        self._out.clear()
        return data

    def outgoing_frames(self) -> list[tuple[bool, bytes]]:
        """The queued frames as (urgent, bytes): answers to commands are urgent, the status
        stream and heartbeats are not, so that a line kept busy by status frames still
        answers at once."""
        frames = [(f[3] in _URGENT, f) for f in self._out]
        self._out.clear()
        return frames

    # -- input
    def receive(self, data: bytes, now_s: float) -> None:
        frames = self.decoder.feed(data)
        # E-stop first: anything queued behind it in this read waits.
        frames.sort(key=lambda f: f.type != T.ESTOP)
        if frames:
            # A command acts on the couch as it is when the command arrives, not as it was
            # before a hold-up of the device's loop (an e-stop brakes a couch that has moved on).
            self.advance(now_s)
        for frame in frames:
            self.last_host_s = now_s
            self._handle(frame, now_s)

    def _handle(self, frame: Frame, now_s: float) -> None:
        try:
            ftype = T(frame.type)
        except ValueError:
            self._send(T.NACK, nack(frame.seq, Nack.UNKNOWN_TYPE, f'type 0x{frame.type:02x}'), frame.seq)
            return
        if ftype not in COMMANDS:
            self._send(T.NACK, nack(frame.seq, Nack.UNKNOWN_TYPE, f'{ftype.name} is not a command'),
                       frame.seq)
            return
        if ftype is T.HELLO:
            version = frame.payload[0] if frame.payload else 0
            if version != PROTOCOL_VERSION:
                self._send(T.NACK, nack(frame.seq, Nack.UNSUPPORTED_VERSION,
                                        f'version {version}; this device speaks {PROTOCOL_VERSION}'),
                           frame.seq)
                return
            self.greeted = True
            self._send(T.HELLO_ACK, self._hello_ack(), frame.seq)
            return
        if not self.greeted:
            self._send(T.NACK, nack(frame.seq, Nack.NOT_ALLOWED, 'no HELLO yet'), frame.seq)
            return
        if ftype is T.HEARTBEAT:
            return  # its arrival is what counts (no answer: it is not a command to execute)
        if frame.seq in self.executed:
            self._send(T.ACK, ack(frame.seq), frame.seq)  # a retry: answered, not executed
            return
        try:
            self._execute(ftype, frame.payload)
        except _Refused as refusal:
            self._send(T.NACK, nack(frame.seq, refusal.reason, str(refusal)), frame.seq)
            return
        self.executed.append(frame.seq)
        self.executed_counts[frame.seq] = self.executed_counts.get(frame.seq, 0) + 1
        if self.on_execute is not None:
            self.on_execute(frame.seq, ftype, frame.payload)
        self._send(T.ACK, ack(frame.seq), frame.seq)

    def _execute(self, ftype: T, payload: bytes) -> None:
        plant = self.plant
        if ftype is T.ESTOP:
            plant.estop()
            self.state = DeviceState.ESTOPPED
        elif ftype is T.STOP:
            plant.stop()
            if self.state is not DeviceState.ESTOPPED:
                self.state = DeviceState.STOPPED
        elif ftype is T.RESET:
            self._disable()
            self.faults = 0
        elif ftype is T.ENABLE:
            if len(payload) != 1:
                raise _Refused(Nack.BAD_PAYLOAD, 'ENABLE takes one byte')
            if payload[0]:
                if self.state in (DeviceState.ESTOPPED, DeviceState.FAULT, DeviceState.STOPPED):
                    raise _Refused(Nack.NOT_ALLOWED, f'{self.state.name.lower()}: reset first')
                self.state = DeviceState.ENABLED
            elif self.state is not DeviceState.ESTOPPED:  # only RESET releases the brakes
                self._disable()
        elif ftype is T.SETPOINT:
            if self.state is not DeviceState.ENABLED:
                raise _Refused(Nack.NOT_ALLOWED, f'device {self.state.name.lower()}, not enabled')
            try:
                q = joints_from(payload)
            except PayloadError as err:
                raise _Refused(Nack.BAD_PAYLOAD, str(err)) from err
            if q.size != 6:
                raise _Refused(Nack.BAD_PAYLOAD, f'{q.size} joints; this couch has 6')
            try:
                plant.set_joint_reference(q)
            except CommandError as err:
                raise _Refused(Nack.OUT_OF_LIMITS, str(err)) from err
        elif ftype is T.POSE:
            if self.state is not DeviceState.ENABLED:
                raise _Refused(Nack.NOT_ALLOWED, f'device {self.state.name.lower()}, not enabled')
            try:
                translation, rotvec = pose_from(payload)
            except PayloadError as err:
                raise _Refused(Nack.BAD_PAYLOAD, str(err)) from err
            pose = np.eye(4)
            pose[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
            pose[:3, 3] = translation
            try:
                plant.set_pose_reference(pose)  # the couch's own reference conversion (IK)
            except CommandError as err:
                raise _Refused(Nack.OUT_OF_LIMITS, str(err)) from err
        elif ftype is T.STATUS_RATE:
            try:
                self.status_rate_hz = status_rate_from(payload)
            except PayloadError as err:
                raise _Refused(Nack.BAD_PAYLOAD, str(err)) from err

    def _disable(self) -> None:
        """To DISABLED (RESET, ENABLE 0): a couch still moving brakes to rest within its
        limits and holds, one braking after a stop goes on braking (``Plant.reset_mode``),
        one e-stopped holds where the brakes stopped it."""
        if self.plant.mode is PlantMode.RUNNING:
            self.plant.halt()
        else:
            self.plant.reset_mode()
        self.state = DeviceState.DISABLED

    def _hello_ack(self) -> bytes:
        identity = f'{self.plant.params.model};{self.device_id};couch_sim mock 1'
        return HelloAck(PROTOCOL_VERSION, 6, self.status_rate_hz, identity).pack()

    # -- time
    def advance(self, now_s: float) -> int:
        """Step the plant through the time up to ``now_s`` (its step ``k`` is at ``k ×
        step_s``), at most ``max_catch_up_steps`` at once; return how many steps it took.
        A plant ahead of ``now_s`` waits (it is never stepped back).

        Raises:
            PlantFault: the simulation left its valid range (the plant is as the faulting
                step left it).
        """
        plant = self.plant
        # The 1e-6 of a step absorbs the rounding of now_s / step_s (0.3 / 0.001 is 299.99…).
        due = math.floor(now_s / plant.params.step_s + 1e-6) - plant.steps
        due = min(due, self.max_catch_up_steps)
        if due <= 0:
            return 0
        plant.run(due)
        return due

    def tick(self, now_s: float) -> None:
        """Watchdog, status and heartbeat at ``now_s``, the plant first stepped up to it."""
        self.advance(now_s)
        if (self.greeted and self.last_host_s is not None
                and now_s - self.last_host_s > self.host_timeout_s
                and not self.faults & FAULT_HEARTBEAT):
            self.faults |= FAULT_HEARTBEAT
            if self.plant.mode is PlantMode.RUNNING:
                self.plant.stop()
            if self.state is not DeviceState.ESTOPPED:
                self.state = DeviceState.FAULT
        if not self.greeted:
            return
        # One status per plant step at most: two of one step would carry the same stamp (a
        # pass whose wait the host's bytes ended, while the stream catches up after a
        # hold-up), and the host refuses a status stamped at or before the last one.
        if now_s >= self._next_status_s and self.plant.steps != self._status_step:
            self._status_step = self.plant.steps
            self._next_status_s = max(self._next_status_s + 1.0 / self.status_rate_hz, now_s - 0.05)
            try:
                payload = self.status().pack()
            except ValueError as err:  # EncodeError, scipy refusing a NaN rotation, PlantFault
                # Nothing is sent rather than a state that is not the couch's.
                self.encode_errors += 1
                self.last_encode_error = str(err)
            else:
                self._send(T.STATUS, payload)
        if now_s >= self._next_heartbeat_s:
            self._next_heartbeat_s = now_s + HEARTBEAT_PERIOD_S
            self._send(T.DEVICE_HEARTBEAT)

    def status(self) -> Status:
        """The couch as the plant's last step left it, stamped with that step's time: the
        positions and the time in one status always belong together (PROTOCOL.md)."""
        plant = self.plant
        pose = plant.table_top_poses()[0]
        return Status(round(plant.time_s * 1e6), self.state, self.faults, plant.joints[0].copy(),
                      plant.joint_velocities[0].copy(), pose[:3, 3].copy(),
                      Rotation.from_matrix(pose[:3, :3]).as_rotvec())


class _Refused(SimError):
    """A command the device answers with NACK ``reason`` (internal: it never leaves
    ``receive``)."""

    def __init__(self, reason: Nack, text: str) -> None:
        super().__init__(text)
        self.reason = reason

