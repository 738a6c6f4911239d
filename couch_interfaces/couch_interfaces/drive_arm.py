"""Arming on the ROS graph: the drive's gate and the controller's arm stream.

The decisions are ``couch_interfaces.arming``'s (pure); this module carries them over rclpy:

- :class:`DriveGate`, in every drive (``couch_plant``, ``couch_ideal_plant``,
  ``couch_bridge``): takes the arms on ``/couch/drive/arm``, tells the drive whether a
  command may be followed (armed, and every publisher on the command's topic the armed
  controller's), and calls the drive's brake once when an arm lapses.
- :class:`ArmStream`, in whatever commands a drive (``couch_controller``,
  ``couch_send_setpoint``, a test's probe): finds the GIDs of its own command publishers on
  the graph and publishes signed arms (or a disarm) for the drives it commands.

Both read the room key from :func:`room_key_path`. Arms are timed on the system clock
(``time.time_ns``), whatever clock the node's ROS time follows: a controller on simulated
time would otherwise arm in bag time.
"""

from __future__ import annotations

import os
import secrets
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.publisher import Publisher

from couch_interfaces import names, qos
from couch_interfaces.arming import (
    ARM_LIFETIME_NS,
    FIELDS,
    Arm,
    ArmGuard,
    ArmSigner,
    RoomKeyError,
    load_or_create_key,
)
from couch_interfaces.params import ParameterSpec

#: The environment variable naming the room key file (a parameter ``room_key_file`` given
#: to a node wins over it).
ROOM_KEY_VAR = 'COUCH_ROOM_KEY_FILE'
#: A drive takes an arm for its lifetime less this, s: the margin for the arm's callback to
#: come after its reception (the watchdog that brakes is restarted in the callback).
LAPSE_MARGIN_S = 0.005
#: The most values an arm's status may carry (its six fields and a few more are allowed).
MAX_ARM_VALUES = 16

ROOM_KEY_PARAMETER = ParameterSpec(
    'room_key_file', '', 'the room key that authenticates arming (a file of mode 0600, '
    f'made on first use; empty: ${ROOM_KEY_VAR}, else ~/.config/couch/room_key)')


def room_key_path(given: str = '') -> Path:
    """The room key file: ``given``, else ``$COUCH_ROOM_KEY_FILE``, else
    ``$XDG_CONFIG_HOME/couch/room_key`` (``~/.config`` without it)."""
    if given:
        return Path(given).expanduser()
    if os.environ.get(ROOM_KEY_VAR):
        return Path(os.environ[ROOM_KEY_VAR]).expanduser()
    config = os.environ.get('XDG_CONFIG_HOME') or os.path.join(os.path.expanduser('~'), '.config')
    return Path(config) / 'couch' / 'room_key'


def read_room_key(given: str = '') -> bytes:
    """The room key (created on first use).

    Raises:
        RoomKeyError: it cannot be made or read, or others can read it.
    """
    path = room_key_path(given)
    try:
        return load_or_create_key(path)
    except OSError as err:
        raise RoomKeyError(f'room key {path}: {err}') from err


def now_ns() -> int:
    """The arms' clock: system time, ns."""
    return time.time_ns()


def _gid_hex(gid: object) -> str:
    return bytes(gid).hex()  # type: ignore[call-overload]  # rclpy gives a list of ints


def publisher_gids(node: Node, topic: str) -> dict[str, str]:
    """Every publisher on ``topic`` now, GID (hex) to its node's full name."""
    found = {}
    for info in node.get_publishers_info_by_topic(topic):
        namespace = info.node_namespace.rstrip('/')
        found[_gid_hex(info.endpoint_gid)] = f'{namespace}/{info.node_name}'
    return found


def own_publisher_gids(node: Node, topics: Sequence[str]) -> tuple[str, ...]:
    """The GIDs of ``node``'s own publishers on ``topics``.

    Raises:
        RoomKeyError: another node of the same name publishes there too (its publishers
            cannot be told from this node's), or this node has none on a topic.
    """
    me = node.get_fully_qualified_name()
    gids = []
    for topic in topics:
        mine = [gid for gid, name in publisher_gids(node, topic).items() if name == me]
        if len(mine) != 1:
            raise RoomKeyError(
                f'{len(mine)} publishers of a node named {me} on {topic}: ' +
                ('another node of that name is on the graph' if mine else 'none of its own'))
        gids.append(mine[0])
    return tuple(gids)


def arm_to_msg(arm: Arm) -> DiagnosticStatus:
    """An arm as the status published on /couch/drive/arm."""
    msg = DiagnosticStatus()
    msg.level = DiagnosticStatus.OK
    msg.name = ','.join(arm.drives)
    msg.message = arm.message
    msg.hardware_id = arm.holder
    msg.values = [KeyValue(key=k, value=v) for k, v in arm.values().items()]
    return msg


class DriveGate:
    """A drive's arming: see the module docstring.

    Args:
        node: the drive's node; its name is the drive's name in arms.
        key: the room key.
        on_lapse: called (in the executor) once each time the drive's arm ends, with the
            reason: the drive brakes to rest and holds.
    """

    def __init__(self, node: Node, key: bytes, on_lapse: Callable[[str], None]) -> None:
        self.node = node
        # An arm holds the drive for its lifetime less a margin, and a watchdog timer of that
        # period, restarted by every arm taken, brakes the drive when none came: within the
        # lifetime of the last arm's arrival. A timer only while armed, and one that does not
        # fire while arms come: a 200 Hz look cost the plant 7 % of a core and its 1 kHz loop
        # a p99 lateness of 600 µs instead of 155 (bench/bench_plant.py).
        lifetime_ns = ARM_LIFETIME_NS - int(LAPSE_MARGIN_S * 1e9)
        self.guard = ArmGuard(key, node.get_name(), lifetime_ns=lifetime_ns)
        self.on_lapse = on_lapse
        self.lock = threading.Lock()
        self.refused_unarmed = 0  # commands refused because no arm held
        self.refused_foreign = 0  # commands refused because of a publisher not the armer's
        self.lapses = 0
        node.create_subscription(DiagnosticStatus, names.TOPIC_DRIVE_ARM, self.on_arm, qos.COMMAND)
        self.watchdog = node.create_timer(lifetime_ns * 1e-9, self.check_lapse)
        self.watchdog.cancel()  # started by the first arm taken

    def on_arm(self, msg: DiagnosticStatus, info: Mapping[str, Any] | None = None) -> None:
        """An arm from the graph: taken, or refused with the reason (logged once a second).

        Its arrival is the middleware's reception time (``info``, system time), not this
        callback's: an executor held up behind other callbacks shortens no arm's life.
        """
        received = info.get('received_timestamp') if info else None
        arrived_ns = int(received) if isinstance(received, int) and received > 0 else now_ns()
        arrived_ns = min(arrived_ns, now_ns())
        if len(msg.values) > MAX_ARM_VALUES:
            with self.lock:
                self.guard.refused['malformed'] = self.guard.refused.get('malformed', 0) + 1
                self.guard.last_refusal = (f'arm refused: {len(msg.values)} values, at most '
                                           f'{MAX_ARM_VALUES}')
            self._warn(self.guard.last_refusal)
            return
        values = {kv.key: kv.value for kv in msg.values if kv.key in FIELDS}
        with self.lock:
            before = self.guard.describe(now_ns())
            taken, reason = self.guard.offer_fields(msg.name, msg.message, values, arrived_ns)
            after = self.guard.describe(now_ns())
            armed = self.guard.armed(now_ns())
        if taken and armed:
            self.watchdog.reset()  # its period from now on
        elif taken:
            self.check_lapse()  # a disarm: brake now
        if not taken and not reason.startswith('arm for drive'):
            self._warn(reason)
        elif after != before:
            self.node.get_logger().info(f'{after}' if after != 'not armed' else reason)

    def _warn(self, text: str) -> None:
        self.node.get_logger().warning(text, throttle_duration_sec=1.0)

    def check_lapse(self) -> None:
        """The watchdog (or a disarm): an arm that ended brakes the drive. While one still
        holds (it came after the watchdog's restart), the watchdog goes on."""
        with self.lock:
            lapsed = self.guard.lapsed(now_ns())
            holder = self.guard.holder
            if not self.guard.armed(now_ns()):
                self.watchdog.cancel()
        if lapsed:
            self.lapses += 1
            who = holder.name if holder is not None else 'the controller'
            self.on_lapse(f'arm of {who} ended: braking to rest')

    def refusal(self, topic: str) -> str | None:
        """Why a command on ``topic`` arriving now may not be followed (None: follow it)."""
        with self.lock:
            if not self.guard.armed(now_ns()):
                self.refused_unarmed += 1
                return self.guard.command_refusal(now_ns(), {})
        why = self.guard.command_refusal(now_ns(), publisher_gids(self.node, topic))
        if why is not None:
            self.refused_foreign += 1
        return why

    def values(self) -> dict[str, str]:
        """The gate's counts and state, for the drive's /diagnostics status."""
        with self.lock:
            guard = self.guard
            state = guard.describe(now_ns())
            refused = sum(guard.refused.values())
            return {
                'armed': str(guard.armed(now_ns())).lower(),
                'arm': state,
                'armed_by': guard.holder.name if guard.armed(now_ns()) and guard.holder else '',
                'arms_taken': str(guard.taken),
                'arms_refused': str(refused),
                **{f'arms_refused.{k}': str(v) for k, v in sorted(guard.refused.items())},
                'last_arm_refusal': guard.last_refusal,
                'arm_lapses': str(self.lapses),
                'arm_ended': guard.ended,
                'commands_refused_unarmed': str(self.refused_unarmed),
                'commands_refused_foreign': str(self.refused_foreign),
            }


class ArmStream:
    """Arms drives for the node that commands them.

    Args:
        node: the commanding node.
        key: the room key.
        publishers: the node's command publishers (their GIDs go into every arm).
        lifetime_ns: how long each arm lasts.
    """

    def __init__(self, node: Node, key: bytes, publishers: Sequence[Publisher],
                 lifetime_ns: int = ARM_LIFETIME_NS) -> None:
        self.node = node
        self.signer = ArmSigner(key, node.get_fully_qualified_name(), secrets.token_hex(16),
                                lifetime_ns)
        self.topics = tuple(p.topic_name for p in publishers)
        self.publisher = node.create_publisher(DiagnosticStatus, names.TOPIC_DRIVE_ARM, qos.COMMAND)
        self.gids: tuple[str, ...] | None = None
        self.sent = 0

    @property
    def holder(self) -> str:
        """How the drives name this commander (as :attr:`Arm.holder`)."""
        return Arm((), self.signer.controller, self.signer.session, 0, 0, (), True).holder

    def resolve(self) -> tuple[str, ...]:
        """The GIDs of the node's command publishers (looked up once).

        Raises:
            RoomKeyError: another node of this node's name publishes on a command topic.
        """
        if self.gids is None:
            self.gids = own_publisher_gids(self.node, self.topics)
        return self.gids

    def arm(self, drives: Sequence[str], armed: bool = True, press: int = 1) -> None:
        """Publish one arm (or, ``armed=False``, a disarm) of ``drives`` for the enable's
        ``press``."""
        gids = self.resolve()
        self.publisher.publish(arm_to_msg(self.signer.make(tuple(drives), now_ns(), gids, armed,
                                                           press)))
        self.sent += 1
