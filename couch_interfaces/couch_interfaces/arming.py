"""Arming a drive: who may move the couch, authenticated under the room key.

Pure code: no ROS, no clock (every time is an argument, integer ns on the system clock that
both ends keep; a room on two hosts keeps them together with NTP or PTP, as the stamps of
every other message already need). The node-side wiring is ``couch_interfaces.drive_arm``.

A drive (the plant node, the ideal plant, the serial bridge) follows setpoints and pose
references only while it is **armed**, and only from the controller that armed it. The
controller arms it while the operator holds the enable and nothing stops motion, by
publishing an :class:`Arm` at 20 Hz or more on ``/couch/drive/arm``; each arm expires by
itself (:data:`ARM_LIFETIME_NS`, 100 ms), so a controller that dies, stalls or loses its link
leaves the drive unarmed within that time, and the drive brakes to rest. An explicit disarm
(``armed=False``) ends it at once.

An arm is authenticated by HMAC-SHA256 (RFC 2104, Python's ``hmac``) under the **room key**,
a random 32-byte secret in a file that only its owner may read (:func:`load_key`). The code
covers the drive's name, the controller's name and session, a counter, the expiry and the
publishers the controller commands through, so that:

- a process without the key cannot make an arm (nor change one: the code would not match);
- a recorded arm (a bag replayed, restamped or not) has expired: its expiry is inside the
  code, and a replay cannot move it;
- an arm sent again within its life (a live replay) is refused by its counter, which must
  grow within a session;
- one controller holds a drive at a time: an arm of another session is refused while the
  holder's arm lives (:class:`ArmGuard`);
- an arm that ended (expired, or disarmed) is not renewed by the same press: each arm
  carries the controller's count of presses of the enable, and once an arm of a press has
  ended, the drive takes only arms of a later press (or of another session). A controller
  that stalls past its arm's life, or loses its link, cannot carry on moving the couch where
  it left off when it comes back: motion needs the enable released and pressed again.

A drive binds the commands it follows to the armed controller by the publishers on its
command topics: the arm names the global ids (GIDs) of the controller's own command
publishers, and a drive takes a command only while every publisher on that topic is one of
them. rclpy's ``MessageInfo`` in Jazzy carries no publisher GID (ros2/rclpy issue 1465), so
a single message cannot be traced to its writer; the ROS graph can, and a stray publisher
(a replayed bag, a test tool, a second controller) then stops the drive following anything,
with the publisher named in the reason, until it is gone. That fails safe: the couch holds.
Why not a code on every command: the standard messages have no field for it (a setpoint's
``frame_id`` is free, a pose reference's is ``iec_fixed``), and the graph check costs one
look-up (40 µs) per command.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import re
import secrets
import stat
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

from couch_interfaces.errors import ContractError

#: How long one arm lasts at most, ns: a drive no longer armed brakes this soon after the
#: controller's last arm (the issue's bound is 100 ms).
ARM_LIFETIME_NS = 100_000_000
#: How far the drive's clock may be behind the controller's, ns: an arm that expires later
#: than the lifetime plus this from the drive's now is refused (the contract's 0.05 s).
CLOCK_SKEW_NS = 50_000_000
#: The least rate at which a controller arms a drive, Hz.
MIN_ARM_RATE_HZ = 20.0
#: The length of the room key, bytes.
KEY_BYTES = 32
#: The first bytes of what the code covers: the protocol and its version.
DOMAIN = b'couch-arm/1'
#: The arm message's ``message`` field, armed or not.
ARM, DISARM = 'arm', 'disarm'

#: An arm's fields, as the values of its diagnostic status.
KEY_CONTROLLER = 'controller'
KEY_SESSION = 'session'
KEY_COUNTER = 'counter'
KEY_EXPIRES_NS = 'expires_ns'
KEY_PUBLISHERS = 'publishers'
KEY_PRESS = 'press'
KEY_MAC = 'mac'
FIELDS = (KEY_CONTROLLER, KEY_SESSION, KEY_COUNTER, KEY_EXPIRES_NS, KEY_PUBLISHERS, KEY_PRESS,
          KEY_MAC)

#: Bounds of an arm's fields (a drive refuses anything longer before it computes a code).
MAX_NAME_CHARS = 256
MAX_PUBLISHERS = 8
MAX_DRIVES = 8
_NAME = re.compile(r'[A-Za-z0-9_/~.-]{1,256}')
_SESSION = re.compile(r'[0-9a-f]{16,64}')
_GID = re.compile(r'[0-9a-f]{32,48}')
_MAC = re.compile(r'[0-9a-f]{64}')
#: Sessions whose last counter a drive remembers (an arm of a session forgotten is still
#: refused unless it is alive and no other session holds the drive).
REMEMBERED_SESSIONS = 64


class ArmError(ContractError):
    """An arm that is malformed, forged, expired, replayed or not this drive's to take."""


class RoomKeyError(ContractError):
    """A room key file that is missing, unreadable, malformed or readable by others."""


# ------------------------------------------------------------------ the room key


def create_key(path: str | Path) -> bool:
    """Create the room key at ``path`` (mode 0600, its folder 0700 if made) unless a file is
    there; True if it was created. Two processes creating it at once get one key (the file
    is created exclusively and written before it is renamed into place)."""
    target = Path(path)
    if target.exists():
        return False
    target.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    temporary = target.with_name(f'.{target.name}.{os.getpid()}.{secrets.token_hex(4)}')
    fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.write(fd, (secrets.token_hex(KEY_BYTES) + '\n').encode('ascii'))
        os.fsync(fd)
    finally:
        os.close(fd)
    try:
        os.link(temporary, target)  # fails if another process put its key there first
    except FileExistsError:
        return False
    finally:
        os.unlink(temporary)
    return True


def load_key(path: str | Path) -> bytes:
    """Read the room key at ``path``.

    Raises:
        RoomKeyError: no such file, not a regular file, readable or writable by the group
            or others (the key would be everyone's), or not 64 hex digits.
    """
    target = Path(path)
    try:
        info = target.stat()
    except OSError as err:
        raise RoomKeyError(f'room key {target}: {err.strerror or err}') from err
    if not stat.S_ISREG(info.st_mode):
        raise RoomKeyError(f'room key {target} is not a regular file')
    if info.st_mode & 0o077:
        raise RoomKeyError(
            f'room key {target} has mode {stat.S_IMODE(info.st_mode):04o}: others can read '
            f'or change it; chmod 600 {target} (and make a new key if others have read it)')
    try:
        text = target.read_text(encoding='ascii').strip()
    except (OSError, UnicodeDecodeError) as err:
        raise RoomKeyError(f'room key {target}: {err}') from err
    if not re.fullmatch(r'[0-9a-f]{64}', text):
        raise RoomKeyError(f'room key {target} does not hold {KEY_BYTES} bytes as 64 hex digits')
    return bytes.fromhex(text)


def load_or_create_key(path: str | Path) -> bytes:
    """The room key at ``path``, created first if there is none (see :func:`create_key`)."""
    create_key(path)
    return load_key(path)


# ------------------------------------------------------------------ arms


@dataclass(frozen=True)
class Arm:
    """One arming (or disarming) of the ``drives`` named by a controller.

    ``controller`` is the controller's node name, ``session`` a random id of its run (so that
    a restarted controller is another session), ``counter`` grows with every arm of the
    session, ``expires_ns`` is when the arm ends (system time, ns), ``publishers`` the GIDs
    (hex) of the publishers whose commands the drive may follow, ``press`` the controller's
    count of presses of the enable, ``mac`` the code over all of it.
    """

    drives: tuple[str, ...]
    controller: str
    session: str
    counter: int
    expires_ns: int
    publishers: tuple[str, ...]
    armed: bool
    press: int = 0
    mac: str = ''

    def signed_bytes(self) -> bytes:
        """What the code covers, unambiguously (fields are checked to hold no NUL)."""
        parts = (','.join(self.drives), self.controller, self.session, str(self.counter),
                 str(self.expires_ns), ','.join(self.publishers), '1' if self.armed else '0',
                 str(self.press))
        return DOMAIN + b'\0' + '\0'.join(parts).encode('utf-8')

    def signed(self, key: bytes) -> Arm:
        """This arm with its code under ``key``."""
        code = hmac.new(key, self.signed_bytes(), hashlib.sha256).hexdigest()
        return Arm(self.drives, self.controller, self.session, self.counter, self.expires_ns,
                   self.publishers, self.armed, self.press, code)

    def verify(self, key: bytes) -> bool:
        """Whether ``mac`` is this arm's code under ``key`` (in constant time)."""
        expected = hmac.new(key, self.signed_bytes(), hashlib.sha256).hexdigest()
        return hmac.compare_digest(expected, self.mac)

    @property
    def holder(self) -> str:
        """The controller and its session, as a drive names its holder."""
        return f'{self.controller}#{self.session[:8]}'

    def values(self) -> dict[str, str]:
        """The fields as the values of a diagnostic status."""
        return {KEY_CONTROLLER: self.controller, KEY_SESSION: self.session,
                KEY_COUNTER: str(self.counter), KEY_EXPIRES_NS: str(self.expires_ns),
                KEY_PUBLISHERS: ','.join(self.publishers), KEY_PRESS: str(self.press),
                KEY_MAC: self.mac}

    @property
    def message(self) -> str:
        return ARM if self.armed else DISARM

    @classmethod
    def parse(cls, drives: str, message: str, values: dict[str, str]) -> Arm:
        """Read an arm from its status's name (the drives, comma-separated), message and
        values.

        Raises:
            ArmError: a field missing, of the wrong form or out of its bounds (named).
        """
        if message not in (ARM, DISARM):
            raise ArmError(f'arm message {message[:40]!r} is neither {ARM!r} nor {DISARM!r}')
        missing = [k for k in FIELDS if k not in values]
        if missing:
            raise ArmError(f'arm without {", ".join(missing)}')
        named = tuple(drives.split(','))
        if len(named) > MAX_DRIVES or not all(_NAME.fullmatch(d) for d in named):
            raise ArmError(f'arm for drives {drives[:80]!r}: at most {MAX_DRIVES} node names, '
                           'comma-separated')
        controller = values[KEY_CONTROLLER]
        if not _NAME.fullmatch(controller):
            raise ArmError(f'arm from controller {controller[:40]!r}: not a node name')
        session = values[KEY_SESSION]
        if not _SESSION.fullmatch(session):
            raise ArmError(f'arm session {session[:40]!r} is not 16-64 hex digits')
        counter = _integer(values[KEY_COUNTER], KEY_COUNTER)
        expires_ns = _integer(values[KEY_EXPIRES_NS], KEY_EXPIRES_NS)
        text = values[KEY_PUBLISHERS]
        publishers = tuple(text.split(',')) if text else ()
        if len(publishers) > MAX_PUBLISHERS or not all(_GID.fullmatch(g) for g in publishers):
            raise ArmError(f'arm publishers {text[:80]!r}: at most {MAX_PUBLISHERS} GIDs '
                           'of 32-48 hex digits, comma-separated')
        press = _integer(values[KEY_PRESS], KEY_PRESS)
        mac = values[KEY_MAC]
        if not _MAC.fullmatch(mac):
            raise ArmError('arm code is not 64 hex digits (HMAC-SHA256)')
        return cls(named, controller, session, counter, expires_ns, publishers,
                   message == ARM, press, mac)


def _integer(text: str, what: str) -> int:
    if not (text.isascii() and text.isdigit() and len(text) <= 19):
        raise ArmError(f'arm {what} {text[:40]!r} is not a non-negative integer')
    value = int(text)
    if value >= 2 ** 63:
        raise ArmError(f'arm {what} {value} is beyond a signed 64-bit integer')
    return value


@dataclass
class ArmSigner:
    """The controller's end: makes the arms of one session, counter growing.

    Args:
        key: the room key.
        controller: the controller's node name.
        session: this run's id (random hex, at least 16 digits).
        lifetime_ns: how long each arm lasts (at most :data:`ARM_LIFETIME_NS`).
    """

    key: bytes
    controller: str
    session: str
    lifetime_ns: int = ARM_LIFETIME_NS
    counter: int = 0

    def __post_init__(self) -> None:
        if not 0 < self.lifetime_ns <= ARM_LIFETIME_NS:
            raise ArmError(f'arm lifetime {self.lifetime_ns} ns: it must be in '
                           f'(0, {ARM_LIFETIME_NS}] ns')

    def make(self, drives: tuple[str, ...], now_ns: int, publishers: tuple[str, ...],
             armed: bool = True, press: int = 0) -> Arm:
        """The next arm (or disarm) of ``drives``, made at ``now_ns`` for the enable's
        ``press`` (its count of presses)."""
        self.counter += 1
        return Arm(tuple(drives), self.controller, self.session, self.counter,
                   now_ns + self.lifetime_ns if armed else now_ns, tuple(publishers),
                   armed, press).signed(self.key)


def ended_text(holder: str, press: int) -> str:
    """How a drive names an arm that ended (``holder`` as :attr:`Arm.holder`)."""
    return f'{holder} press {press}'


@dataclass(frozen=True)
class Holder:
    """Who holds a drive armed, until when, and whose commands it follows."""

    controller: str
    session: str
    until_ns: int
    publishers: frozenset[str]
    press: int = 0

    @property
    def name(self) -> str:
        return f'{self.controller}#{self.session[:8]}'


@dataclass
class ArmGuard:
    """The drive's end: which arms it takes, whether it is armed, whose commands it follows.

    Args:
        key: the room key.
        drive: this drive's name (arms for another drive are not refusals: counted apart).
        lifetime_ns: the longest an arm holds the drive from its arrival.
        skew_ns: how far ahead of the drive's clock an arm's expiry may lie beyond it.
    """

    key: bytes
    drive: str
    lifetime_ns: int = ARM_LIFETIME_NS
    skew_ns: int = CLOCK_SKEW_NS
    holder: Holder | None = None
    #: Arms taken, and arms for other drives seen.
    taken: int = 0
    other_drives: int = 0
    #: Refused arms by reason kind (malformed, forged, expired, future, replayed, taken).
    refused: dict[str, int] = field(default_factory=dict)
    last_refusal: str = ''
    #: Whose arm ended last, and of which press (:func:`ended_text`; '' before any).
    ended: str = ''
    _counters: OrderedDict[str, int] = field(default_factory=OrderedDict)
    _lapse_pending: bool = False

    def armed(self, now_ns: int) -> bool:
        """Whether an arm holds the drive at ``now_ns``."""
        return self.holder is not None and now_ns < self.holder.until_ns

    def _refuse(self, kind: str, reason: str) -> tuple[bool, str]:
        self.refused[kind] = self.refused.get(kind, 0) + 1
        self.last_refusal = reason
        return False, reason

    def offer_fields(self, drives: str, message: str, values: dict[str, str],
                     now_ns: int) -> tuple[bool, str]:
        """An arm as it arrived (status name, message, values): parse, then :meth:`offer`."""
        try:
            arm = Arm.parse(drives, message, values)
        except ArmError as err:
            return self._refuse('malformed', f'arm refused: {err}')
        return self.offer(arm, now_ns)

    def offer(self, arm: Arm, now_ns: int) -> tuple[bool, str]:
        """Take or refuse ``arm`` at ``now_ns``: (taken, reason).

        A refused arm changes nothing: the drive stays as armed, or unarmed, as it was.
        """
        if self.drive not in arm.drives:
            self.other_drives += 1
            return False, f'arm for drive {",".join(arm.drives)}, not {self.drive}'
        if not arm.verify(self.key):
            return self._refuse('forged', f'arm from {arm.holder} refused: its code does not '
                                          'match the room key (no key, another key, or changed)')
        if arm.armed and arm.expires_ns <= now_ns:
            ago_ms = (now_ns - arm.expires_ns) * 1e-6
            return self._refuse('expired', f'arm from {arm.holder} refused: it expired '
                                           f'{ago_ms:.1f} ms ago (recorded, replayed or late)')
        if arm.expires_ns - now_ns > self.lifetime_ns + self.skew_ns:
            ahead_ms = (arm.expires_ns - now_ns) * 1e-6
            return self._refuse('future', f'arm from {arm.holder} refused: it expires '
                                          f'{ahead_ms:.0f} ms ahead, beyond the '
                                          f'{self.lifetime_ns * 1e-6:.0f} ms an arm lasts')
        last = self._counters.get(arm.session)
        if last is not None and arm.counter <= last:
            return self._refuse('replayed', f'arm from {arm.holder} refused: counter '
                                            f'{arm.counter} not above {last} (replayed)')
        holder = self.holder
        held_by_other = (holder is not None and now_ns < holder.until_ns
                         and holder.session != arm.session)
        if held_by_other and holder is not None:
            return self._refuse('taken', f'arm from {arm.holder} refused: the drive is armed '
                                         f'by {holder.name} (one commander at a time)')
        if (arm.armed and holder is not None and holder.session == arm.session
                and now_ns >= holder.until_ns and arm.press <= holder.press):
            return self._refuse('lapsed', f'arm from {arm.holder} refused: its arm of press '
                                          f'{holder.press} ended; motion needs the enable '
                                          'released and pressed again')
        self._remember(arm.session, arm.counter)
        if not arm.armed:
            if holder is not None and holder.session == arm.session:
                self._end(now_ns)
            return True, f'disarmed by {arm.holder}'
        # The arm holds for its lifetime from its arrival: the drive brakes when no arm has
        # reached it for that long (a hold-to-run timed where the couch is). An arm delivered
        # late (a busy machine) still counts from its arrival, so late delivery alone does not
        # stop a healthy room; one that arrives expired is refused above, which bounds what a
        # held-back copy can add to at most one lifetime past its own expiry.
        until = now_ns + self.lifetime_ns
        self.holder = Holder(arm.controller, arm.session, until, frozenset(arm.publishers),
                             arm.press)
        self._lapse_pending = True
        self.taken += 1
        return True, f'armed by {arm.holder} until {until}'

    def _remember(self, session: str, counter: int) -> None:
        self._counters[session] = counter
        self._counters.move_to_end(session)
        while len(self._counters) > REMEMBERED_SESSIONS:
            self._counters.popitem(last=False)

    def _end(self, now_ns: int) -> None:
        holder = self.holder
        if holder is not None:
            self.holder = Holder(holder.controller, holder.session, min(holder.until_ns, now_ns),
                                 holder.publishers, holder.press)

    def lapsed(self, now_ns: int) -> bool:
        """True once after an arm ended (expired or disarmed): the drive then brakes.
        :attr:`ended` then names whose arm, and of which press."""
        if self._lapse_pending and not self.armed(now_ns):
            self._lapse_pending = False
            if self.holder is not None:
                self.ended = ended_text(self.holder.name, self.holder.press)
            return True
        return False

    def command_refusal(self, now_ns: int, publishers: dict[str, str]) -> str | None:
        """Why a command may not be followed at ``now_ns`` (None: follow it).

        ``publishers``: every publisher on the command's topic, GID (hex) to its node's name,
        as the ROS graph shows them when the command is taken.
        """
        holder = self.holder
        if holder is None or now_ns >= holder.until_ns:
            return 'the drive is not armed (no operator\'s controller holds the enable)'
        foreign = sorted((node, gid) for gid, node in publishers.items()
                         if gid not in holder.publishers)
        if foreign:
            node, gid = foreign[0]
            more = f' and {len(foreign) - 1} more' if len(foreign) > 1 else ''
            return (f'the topic has a publisher that {holder.name} does not own ({node}, gid '
                    f'{gid[:24]}{more}): the drive follows only the controller that armed it')
        return None

    def describe(self, now_ns: int) -> str:
        """The arm's state in a few words, for /diagnostics."""
        if self.armed(now_ns) and self.holder is not None:
            return f'armed by {self.holder.name}'
        return 'not armed'
