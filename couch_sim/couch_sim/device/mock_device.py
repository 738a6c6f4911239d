"""``couch_mock_device``: a simulated couch controller behind a real pseudo-terminal.

    couch_mock_device [--port-link PATH] [--model hexapod] [--baud 115200] [--status-rate-hz 100]
                      [--ber 0] [--drop-rate 0] [--latency-s 0] [--silence-at-s T --silence-s D]
                      [--disconnect-at-s T --disconnect-s D] [--seed 1] [--log-commands FILE]

What it emulates: a couch controller on a serial line that speaks couch_bridge's protocol
(``PROTOCOL.md``) — handshake, commands acknowledged exactly once, e-stop first, a status
stream and heartbeats, a host-silence watchdog — and runs the ``couch_sim`` plant of the
model (internal trajectory generator, PID, mechanics) in real time at 1 kHz, so that the
feedback is physical. It opens a pseudo-terminal pair (``os.openpty``): the driver talks to
the slave side through the kernel's tty layer, exactly as to a USB-serial adapter, and
``--port-link`` makes a stable path to it. The line's speed is emulated: it writes at most
``baud / 10`` bytes per second (a pty itself has no baud rate). Faults: bit errors at a given
rate (``--ber``) and dropped bytes (``--drop-rate``) on both directions, added latency on
what it sends, a silence (it stops sending and reading) and a disconnect (the pty closes and
a new one appears at the same link path after ``--disconnect-s``); the silence and the
disconnect come ``--silence-at-s`` and ``--disconnect-at-s`` after the first handshake.

What it does not emulate: electrical effects, flow control (RTS/CTS, XON/XOFF), the
host→device line rate (bytes from the host arrive as fast as the pty delivers them),
drive faults or the timing jitter of a real controller's firmware.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import select
import signal
import sys
import textwrap
import time
import tty
from collections import deque
from collections.abc import Sequence
from pathlib import Path

from couch_bridge.messages import STATUS_RATE_MAX_HZ, STATUS_RATE_MIN_HZ
from couch_interfaces.collector import CollectorWatch, freeze_startup_heap
from couch_interfaces.pacing import Pacer
from couch_interfaces.realtime import RealtimeRequest, make_process_realtime
from couch_sim.device.engine import CouchDevice
from couch_sim.plant.core import Plant, PlantParameters

#: What --help says it does, and its example command line.
_SUMMARY = (
    "A simulated couch controller behind a real pseudo-terminal: it speaks couch_bridge's "
    'serial protocol (PROTOCOL.md: handshake, commands acknowledged once, e-stop first, '
    'status stream, heartbeats, host-silence watchdog) and runs the couch_sim plant of the '
    'model in real time at 1 kHz. --port-link makes a stable path to the pty; the line '
    'speed and faults (bit errors, dropped bytes, latency, silence, disconnect) are '
    'emulated (the silence and the disconnect timed from the first handshake); electrical '
    'effects, flow control and firmware timing jitter are not.'
)
_EXAMPLE = 'couch_mock_device --port-link /tmp/couch_tty --model hexapod --baud 921600'


class Faults:
    """Byte-level fault injection, seeded."""

    def __init__(self, ber: float, drop_rate: float, seed: int) -> None:
        self.ber, self.drop_rate = ber, drop_rate
        self.rng = random.Random(seed)
        self.flipped = 0
        self.dropped = 0

    def apply(self, data: bytes) -> bytes:
        if not data or (self.ber <= 0.0 and self.drop_rate <= 0.0):
            return data
        out = bytearray()
        for byte in data:
            if self.drop_rate and self.rng.random() < self.drop_rate:
                self.dropped += 1
                continue
            if self.ber:
                # Bits in error in this byte: P(at least one) = 1 - (1 - ber)^8.
                if self.rng.random() < 8.0 * self.ber:
                    byte ^= 1 << self.rng.randrange(8)
                    self.flipped += 1
            out.append(byte)
        return bytes(out)


#: The longest wait for the host's bytes in one pass (they end it at once), s: the plant is
#: stepped and the status stream sent at least this often. 0.5 ms cost 28 % of a core.
POLL_S = 0.001
#: Longest --device-id: what HELLO_ACK's identity leaves beside the model and firmware.
MAX_DEVICE_ID_BYTES = 200

class PtyLine:
    """The device end of a pseudo-terminal pair, with a stable link path to the slave."""

    def __init__(self, link: Path | None) -> None:
        self.link = link
        self.master = -1
        self.open()

    def open(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        self.slave_name = os.ttyname(slave)
        os.close(slave)  # the host opens it by name; the master keeps the pair alive
        os.set_blocking(master, False)
        self.master = master
        if self.link is not None:
            tmp = self.link.with_name(self.link.name + '.new')
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(self.slave_name)
            os.replace(tmp, self.link)

    def close(self) -> None:
        if self.master >= 0:
            os.close(self.master)
            self.master = -1
        if self.link is not None:
            self.link.unlink(missing_ok=True)

    @property
    def path(self) -> str:
        return str(self.link) if self.link is not None else self.slave_name


#: Status and heartbeat frames that may wait for the line; older ones are dropped.
MAX_WAITING_FRAMES = 8


def realtime_request(args: argparse.Namespace) -> RealtimeRequest:
    """The scheduling ``--thread-priority``, ``--lock-memory`` and ``--cpu`` ask for."""
    return RealtimeRequest(priority=args.thread_priority, lock_memory=args.lock_memory,
                           cpus=() if args.cpu == -1 else (args.cpu,))


def run(args: argparse.Namespace) -> int:
    params = PlantParameters.load(args.params, args.model) if args.params else \
        PlantParameters.load(None, args.model)
    # Load the compiled step before the line opens: the first call takes long enough on a
    # busy machine for a host's handshake to time out.
    Plant(params).step()
    plant = Plant(params)
    device = CouchDevice(plant, device_id=args.device_id or f'couch-mock-{os.getpid()}',
                         status_rate_hz=args.status_rate_hz, host_timeout_s=args.host_timeout_s)
    # The device's loop is its 1 kHz plant and its line: real time, ahead of other work.
    realtime = make_process_realtime(realtime_request(args))
    for problem in realtime.problems:
        print(f'couch_mock_device: {problem}', file=sys.stderr, flush=True)
    # Before the line says the device is up: a stop right after it must end the loop.
    stop: list[int] = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    line = PtyLine(Path(args.port_link) if args.port_link else None)
    # Line-buffered: a test reading the log while the device runs sees every command executed
    # so far (block-buffered, a live read found nothing, and "no SETPOINT reached the
    # device" held whatever the device had executed).
    log = (open(args.log_commands, 'w', encoding='utf-8', buffering=1)  # noqa: SIM115
           if args.log_commands else None)
    if log is not None:
        device.on_execute = lambda seq, ftype, payload: log.write(
            f'{seq} {ftype.name} {payload.hex()}\n')
    to_host = Faults(args.ber, args.drop_rate, args.seed)
    from_host = Faults(args.ber, args.drop_rate, args.seed + 1)
    print(f'couch_mock_device: {args.model} couch on {line.path} ({line.slave_name}), '
          f'{args.baud} baud, {realtime.describe()}', flush=True)
    step_s = params.step_s
    bytes_per_s = args.baud / 10.0
    budget = 0.0
    pending: deque[tuple[float, bool, bytes]] = deque()  # (due time, urgent, frame) for latency
    urgent: deque[bytes] = deque()  # answers go before the status stream, frame by frame
    bulk: deque[bytes] = deque()
    outbox = bytearray()  # the frame being written
    disconnected_until: float | None = None
    reconnected = False
    reported = 0.0
    reported_errors = 0
    greeted_at: float | None = None  # t of the first handshake: the faults count from it
    silent = False
    # The collector never walks the start-up heap in the loop (its one full collection now).
    freeze_startup_heap()
    collector = CollectorWatch().install()
    pacer = Pacer(int(round(step_s * 1e9)))
    # The device's time starts on the pacer's grid, so that a pass on time builds its status
    # as its plant's step is due. Started before the collection above (about 80 ms), the
    # grid lay a random fraction of a step after the plant's: every status went out that much
    # after its stamp but those built in a pass the host's bytes woke, and after a hold-up
    # such a pass moved the host's estimate of the device's clock by up to that fraction
    # (0.27 to 0.29 ms in three runs of the freeze test, 0.16 to 0.20 ms since).
    start = pacer.start_ns * 1e-9
    last = start

    def read_line(timeout_s: float) -> bool:
        """Take the host's input, waiting at most ``timeout_s`` for it (or sleep that long
        while the line is closed or silent); True if input came."""
        if line.master < 0 or silent:
            time.sleep(timeout_s)
            return False
        ready, _, _ = select.select([line.master], [], [], timeout_s)
        if not ready:
            return False
        try:
            data = os.read(line.master, 4096)
        except OSError:
            # Nobody on the other end (yet): the master is "ready" with EIO at once, and
            # without this wait the loop took a whole core.
            time.sleep(POLL_S)
            return False
        if data:
            device.receive(from_host.apply(data), time.monotonic() - start)
        return bool(data)

    def wait_on_line(seconds: float) -> bool:
        """The pacer's idle wait: the line; False, to run a pass now, when input came or
        on a stop."""
        return not stop and not read_line(min(seconds, POLL_S)) and not stop

    while not stop:
        now = time.monotonic()
        t = now - start
        if greeted_at is None and device.greeted:
            greeted_at = t
        # Faults of the line as a whole, timed from the first handshake (so that a host that
        # starts late on a busy machine still meets them connected).
        f = -math.inf if greeted_at is None else t - greeted_at
        silent = args.silence_s > 0 and args.silence_at_s <= f < args.silence_at_s + args.silence_s
        if (disconnected_until is None and not reconnected and args.disconnect_s > 0
                and args.disconnect_at_s <= f < args.disconnect_at_s + args.disconnect_s):
            line.close()
            disconnected_until = t + args.disconnect_s
            print('couch_mock_device: disconnected', flush=True)
        if disconnected_until is not None and t >= disconnected_until:
            line.open()
            disconnected_until, reconnected = None, True  # once
            outbox.clear()
            pending.clear()
            urgent.clear()
            bulk.clear()
            print(f'couch_mock_device: back on {line.path}', flush=True)
        # A pass per step of the plant, on the pacer's grid (it counts the late ones); the
        # wait reads the line, and a pass runs as soon as the host's input arrives. The
        # device steps its plant itself, up to the time it is given (``CouchDevice.advance``:
        # its receive and its tick), so that what it executes and reports is the couch at
        # that time however late the pass (issue 31: a pass whose wait the host's bytes ended
        # after a hold-up stepped nothing, and its status had the positions of before it).
        pacer.wait(wait_on_line)
        # What the host sent meanwhile is read first (a pass that found its deadline passed
        # did not wait on the line, and the watchdog would count frames waiting in the pty
        # as never sent).
        read_line(0.0)
        now = time.monotonic()
        t = now - start
        connected = line.master >= 0
        device.tick(t)
        produced = device.outgoing_frames()
        if not (silent or not connected):
            for is_urgent, frame in produced:
                pending.append((now + args.latency_s, is_urgent, to_host.apply(frame)))
        while pending and pending[0][0] <= now:
            _, is_urgent, frame = pending.popleft()
            (urgent if is_urgent else bulk).append(frame)
        # As a UART with a transmit FIFO: every whole frame the line's rate allows goes out
        # in this pass, answers first (one frame per pass fell behind the status stream
        # whenever a pass took longer than the stream's period, as on a busy machine).
        budget = min(budget + (now - last) * bytes_per_s, 2048.0)
        last = now
        while (urgent or bulk) and len(outbox) < budget:
            outbox += (urgent or bulk).popleft()
        # The line's rate: at most baud/10 bytes per second.
        if outbox and connected and budget >= 1.0:
            n = min(len(outbox), int(budget))
            try:
                written = os.write(line.master, bytes(outbox[:n]))
            except (BlockingIOError, OSError):
                written = 0
            del outbox[:written]
            budget -= written
        while len(bulk) > MAX_WAITING_FRAMES:
            # A line slower than the stream, or a host that does not read: the oldest status
            # frames are dropped, as a device streams its present state, never a backlog.
            bulk.popleft()
        # A status that does not encode: the first at once, then with the periodic report.
        first_error = device.encode_errors and not reported_errors
        if device.encode_errors > reported_errors and (first_error or t - reported >= 10.0):
            reported_errors = device.encode_errors
            print(f'couch_mock_device: {device.encode_errors} status frame(s) not sent, the '
                  f'state does not encode: {device.last_encode_error}', flush=True)
        if t - reported >= 10.0:
            reported = t
            stats = device.decoder.stats
            print(f'couch_mock_device: t={t:.0f} s, frames {stats.frames}, bad crc {stats.bad_crc}, '
                  f'flipped {to_host.flipped + from_host.flipped}, dropped '
                  f'{to_host.dropped + from_host.dropped}, executed {len(device.executed_counts)}, '
                  f'state {device.state.name.lower()}; loop {pacer.steps} steps, '
                  f'{pacer.late_steps} late; collector {collector.describe()}', flush=True)
    line.close()
    if log is not None:
        log.close()
    twice = sum(1 for c in device.executed_counts.values() if c > 1)
    print(f'couch_mock_device: stopped; {len(device.executed_counts)} commands executed, '
          f'{twice} more than once, {device.decoder.stats.bad_crc} corrupted frames dropped; '
          f'{loop_report(pacer)}; collector {collector.describe()}', flush=True)
    return 0


def loop_report(pacer: Pacer) -> str:
    """The plant loop's pacing since the start, as the last line gives it:
    ``loop 1000 steps, 0 late, lateness p50 20 us, p99 60 us, p99.9 200 us, max 400 us``
    (over the pacer's window of the last 60 000 wake-ups). The periodic lines give the
    counts only: the percentiles over the window take about 1 ms, which the loop's own
    thread would spend between two steps."""
    q = pacer.percentiles_us()
    return (f'loop {pacer.steps} steps, {pacer.late_steps} late, lateness p50 {q["p50"]:.0f} us, '
            f'p99 {q["p99"]:.0f} us, p99.9 {q["p999"]:.0f} us, max {q["max"]:.0f} us')


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog='couch_mock_device', description=textwrap.fill(_SUMMARY, 88),
        epilog=f'example:\n  {_EXAMPLE}', formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--port-link', help='symlink to create to the pty slave (default: print it)')
    p.add_argument('--model', default='hexapod', choices=('tilt_roll', 'hexapod', 'pps'))
    p.add_argument('--device-id', default='',
                   help='the id (serial number) in its HELLO_ACK (default: couch-mock-PID)')
    p.add_argument('--params', help='plant parameter file (default: the packaged one)')
    p.add_argument('--baud', type=int, default=115200)
    p.add_argument('--status-rate-hz', type=int, default=100)
    p.add_argument('--host-timeout-s', type=float, default=0.5)
    p.add_argument('--ber', type=float, default=0.0, help='bit error rate, both directions')
    p.add_argument('--drop-rate', type=float, default=0.0, help='fraction of bytes dropped')
    p.add_argument('--latency-s', type=float, default=0.0, help='added to what the device sends')
    p.add_argument('--silence-at-s', type=float, default=0.0,
                   help='go silent (send and read nothing) this long after the first handshake')
    p.add_argument('--silence-s', type=float, default=0.0, help='for this long (0: never)')
    p.add_argument('--disconnect-at-s', type=float, default=0.0,
                   help='close the pty this long after the first handshake')
    p.add_argument('--disconnect-s', type=float, default=0.0,
                   help='open a new one at the same link after this long (0: never close)')
    p.add_argument('--seed', type=int, default=1)
    p.add_argument('--log-commands', help='write every executed command (seq type payload) here')
    p.add_argument('--thread-priority', type=int, default=0,
                   help='SCHED_FIFO priority of its loop, 0 for the default policy (default: '
                        '%(default)s; the room uses 50; refused without the privilege, with '
                        'one warning)')
    p.add_argument('--lock-memory', action='store_true', help='lock its memory (mlockall)')
    p.add_argument('--cpu', type=int, default=-1, help='the CPU its loop runs on (default: any)')
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    for name in ('ber', 'drop_rate', 'latency_s', 'silence_s', 'disconnect_s'):
        if getattr(args, name) < 0:
            print(f'couch_mock_device: --{name.replace("_", "-")} must be >= 0', file=sys.stderr)
            return 2
    if not STATUS_RATE_MIN_HZ <= args.status_rate_hz <= STATUS_RATE_MAX_HZ:
        print(f'couch_mock_device: --status-rate-hz must be within {STATUS_RATE_MIN_HZ}..'
              f'{STATUS_RATE_MAX_HZ} (the protocol\'s STATUS_RATE), got {args.status_rate_hz}',
              file=sys.stderr)
        return 2
    problem = realtime_request(args).problem()
    if problem is not None:
        print(f'couch_mock_device: {problem}', file=sys.stderr)
        return 2
    # The id is a field of HELLO_ACK's `model;device id;firmware`, at most its 508 bytes.
    if ';' in args.device_id or len(args.device_id.encode()) > MAX_DEVICE_ID_BYTES:
        print(f'couch_mock_device: --device-id must have no ";" and at most '
              f'{MAX_DEVICE_ID_BYTES} bytes, got {args.device_id[:40]!r}'
              f'{"…" if len(args.device_id) > 40 else ""}', file=sys.stderr)
        return 2
    return run(args)


if __name__ == '__main__':
    raise SystemExit(main())
