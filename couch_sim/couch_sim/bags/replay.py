"""``couch_replay``: play a rosbag2 bag's topics with their original timing, like ``ros2 bag play``.

    couch_replay --ros-args -p bag:=BAG [-p rate:=1.0] [-p loop:=false] [-p start_offset_s:=0.0]
                 [-p delay_s:=0.0] [-p topics:="['/patient/tumor_position']"] [-p clock:=false]
                 [-p restamp:=false] [-p exit_when_done:=true] [-p wait_for_subscribers_s:=5.0]
                 [-p min_subscribers:=1]

Reads the bag with ``couch_sim.bags.storage.BagSource`` (split bags, metadata versions 4–9) and
publishes each message's CDR bytes as recorded, from a dedicated thread that sleeps until
0.5 ms before each message's time and then waits actively. ``rate`` scales time,
``start_offset_s`` skips the bag's beginning, ``delay_s`` waits before playing, ``loop``
starts over, ``topics`` selects, ``clock`` publishes the bag's time on ``/clock`` (every
25 ms and with each message), and ``restamp`` shifts the header stamps of stamped messages by
the same amount as their play time (so that a replayed trace looks live to a node that
checks stamp ages). Before playing it waits, up to ``wait_for_subscribers_s``, until
every topic has ``min_subscribers`` matched subscriptions: a recorder subscribes only once it
has discovered the replay's publisher, and what was published before that is lost to it (as
is everything a volatile topic carried before a subscriber matched). A bag or topic it
cannot play (unknown type, unparseable definition, a type not installed here) stops it at
start with the topic and the reason.

Safe by default: the command topics (``names.COMMAND_TOPICS``: ``/couch/setpoint``,
``/couch/reference_pose``, ``/couch/correction_request``, ``/couch/drive/arm``) are played
only when ``topics`` names them, since a replayed command could move a couch that someone
else operates. ``topics`` empty plays every other topic of the bag. The start line and the
``left_out`` value of the ``/diagnostics`` status say which topics of the bag are not played
and why; a command topic that is named is played, with a warning. A bag of command topics
alone, none of them named, stops it at start (exit 2) with the reason.

Publish lateness p50/p99/p99.9/max and the messages more than 1 ms late go to
``/diagnostics`` and the log. A thread of its own reads the bag 2 000 messages ahead of the
playing thread (``storage.read_ahead``), so that reading a chunk of the bag never holds a
message up.
"""

from __future__ import annotations

import itertools
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.duration import Duration
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from couch_interfaces import names, qos
from couch_interfaces.collector import CollectorWatch, freeze_startup_heap
from couch_interfaces.conversions import Level, Status, status_to_msg, time_from_ns
from couch_interfaces.errors import ContractError
from couch_interfaces.node_support import (
    CouchNode,
    declare_parameters,
    publish_unless_shut_down,
    run_node,
)
from couch_interfaces.pacing import Pacer
from couch_interfaces.params import NodeHelp, ParameterSpec
from couch_interfaces.realtime import (
    RealtimePolicy,
    make_process_realtime,
    realtime_parameters,
    request_from_parameters,
)
from couch_sim.bags.record import message_class
from couch_sim.bags.storage import (
    BagSource,
    TopicSelection,
    read_ahead,
    read_stamp_ns,
    restamp_cdr,
)
from couch_sim.errors import BagError

#: Sleep until this long before a message is due, then wait actively, s.
SPIN_BEFORE_S = 0.0005
CLOCK_PERIOD_S = 0.025
#: The pacer's grid period; unused, the replay waits for each message's own time, ns.
PACER_PERIOD_NS = 1_000_000
#: A message published more than this after its time counts as late (one step of a 1 kHz
#: stream), s.
LATE_S = 0.001
#: How many messages a thread of their own reads ahead of the playing thread (2 s at 1 kHz).
READ_AHEAD = 2000
#: Python's thread switch interval in the replay, s (default 5 ms): the playing thread gets
#: the interpreter lock back this soon from the reading one when a message is due.
GIL_SWITCH_INTERVAL_S = 0.0001
#: At the end, wait at most this long for reliable subscribers to acknowledge every message.
ACK_TIMEOUT_S = 5.0


def left_out(selection: TopicSelection) -> str:
    """The topics of the bag that are not played, and why, in one line ('none' if none).

    For the start line and the ``left_out`` value of ``/diagnostics``:
    ``/couch/setpoint (command topic: played only when named in topics); /clock (not in
    topics)``.
    """
    parts = []
    if selection.held_back:
        kind = 'command topic' if len(selection.held_back) == 1 else 'command topics'
        parts.append(f'{", ".join(selection.held_back)} ({kind}: played only when named in '
                     'topics)')
    if selection.not_named:
        parts.append(f'{", ".join(selection.not_named)} (not in topics)')
    return '; '.join(parts) or 'none'


def commands_played(selection: TopicSelection) -> tuple[str, ...]:
    """The command topics among those played (each was named in ``topics``)."""
    return tuple(t for t in selection.played if t in names.COMMAND_TOPICS)


def check_something_to_play(bag: str, selection: TopicSelection) -> TopicSelection:
    """Return ``selection`` if it plays a topic.

    Raises:
        ContractError: it plays none: the bag has no topic, or only command topics and
            ``topics`` names none of them.
    """
    if selection.played:
        return selection
    if selection.held_back:
        raise ContractError(
            f'{bag}: nothing to play: the bag has only command topics '
            f'({", ".join(selection.held_back)}), which are played only when named '
            f'(-p topics:="{list(selection.held_back)}")')
    raise ContractError(f'{bag}: no topic to play')


class _ShutDown(Exception):
    """The context shut down (SIGINT, SIGTERM) while playing: an ordinary end."""


PARAMETERS = (
    ParameterSpec('bag', '', 'rosbag2 bag folder to play', required=True,
                  example='room_bag'),
    ParameterSpec('rate', 1.0, 'time scale (2.0: twice as fast)', exclusive_minimum=0.0),
    ParameterSpec('loop', False, 'start over at the end'),
    ParameterSpec('start_offset_s', 0.0, 'skip this much of the bag\'s beginning', unit='s',
                  minimum=0.0),
    ParameterSpec('delay_s', 0.0, 'wait this long before playing', unit='s', minimum=0.0),
    ParameterSpec('topics', ('',), 'topics to play (empty: all but the command topics '
                  f'{", ".join(names.COMMAND_TOPICS)}, which are played only when named '
                  'here)'),
    ParameterSpec('clock', False, 'publish the bag\'s time on /clock'),
    ParameterSpec('restamp', False, 'shift header stamps by as much as the play time, so that '
                  'replayed messages look live'),
    ParameterSpec('exit_when_done', True, 'end the process after the last message (unless '
                  'loop)'),
    ParameterSpec('wait_for_subscribers_s', 5.0, 'before playing, wait up to this long for '
                  'every topic to have min_subscribers (then warn and play)', unit='s',
                  minimum=0.0),
    ParameterSpec('min_subscribers', 1, 'subscribers per topic to wait for (a recorder is '
                  'one)', minimum=0),
    *realtime_parameters('playing thread'),
)

HELP = NodeHelp(
    'couch_replay',
    'Plays a rosbag2 bag\'s topics with their original timing, like ros2 bag play: each '
    'message\'s CDR bytes as recorded, from a thread that sleeps until just before each '
    'message is due. Split bags and metadata versions 4-9 are read; a topic whose type is not '
    'installed stops it at start with the reason. Command topics '
    f'({", ".join(names.COMMAND_TOPICS)}) are played only when topics names them; the start '
    'line and /diagnostics (left_out) say which topics of the bag are left out and why, and a '
    'bag of command topics alone, none named, stops it at start. Publish lateness '
    'p50/p99/p99.9/max goes to /diagnostics and the log.',
    PARAMETERS,
    "couch_replay --ros-args -p bag:=room_bag -p rate:=2.0 "
    "-p topics:=\"['/patient/tumor_position']\"",
)


class ReplayNode(CouchNode):
    def __init__(self) -> None:
        super().__init__('couch_replay')
        p = declare_parameters(self, PARAMETERS)
        bag = p['bag']
        self.rate = float(p['rate'])
        self.loop = bool(p['loop'])
        self.offset_s = float(p['start_offset_s'])
        self.delay_s = float(p['delay_s'])
        topics = [t for t in p['topics'] if t]
        self.clock = bool(p['clock'])
        self.restamp = bool(p['restamp'])
        self.exit_when_done = bool(p['exit_when_done'])
        self.wait_for_subscribers_s = float(p['wait_for_subscribers_s'])
        self.min_subscribers = int(p['min_subscribers'])
        self.realtime_request = request_from_parameters(p)
        self.realtime: RealtimePolicy | None = None  # set by the playing thread
        self.pacer = Pacer(PACER_PERIOD_NS)  # replaced by the playing thread's
        try:
            self.source = BagSource(bag, topics, held_back=names.COMMAND_TOPICS)
            self.selection = check_something_to_play(bag, self.source.selection)
            self.publishers_by_topic = {}
            self.stamped = {}
            for topic, info in self.source.topics.items():
                try:
                    cls = message_class(info.msgtype)
                except (ImportError, AttributeError, ValueError):
                    raise BagError(f'topic {topic}: type {info.msgtype} is not installed in this '
                                   'ROS environment') from None
                latched = 'transient_local' in info.qos.lower()
                profile = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                                     reliability=ReliabilityPolicy.RELIABLE,
                                     durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                                     else DurabilityPolicy.VOLATILE)
                self.publishers_by_topic[topic] = self.create_publisher(cls, topic, profile)
                self.stamped[topic] = self.source.header_first(info.msgtype)
        except BagError as err:
            raise ContractError(str(err)) from err
        self.clock_pub = self.create_publisher(Clock, names.TOPIC_CLOCK, qos.STATE) \
            if self.clock else None
        self.diag_pub = self.create_publisher(DiagnosticArray, names.TOPIC_DIAGNOSTICS, qos.STATE)
        self.lateness_s: list[float] = []
        self.published = 0
        self.loops = 0
        self.done = False
        self.running = True
        self.stopped_by_shutdown = False
        # A stop signal shuts the context down before destroy_node() runs: stop at once.
        self.context.on_shutdown(self._on_context_shutdown)
        self.create_timer(1.0, self.publish_diagnostics)
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        freeze_startup_heap()  # the collector's walks of the start-up heap held messages up
        self.collector = CollectorWatch().install()  # its pauses hold the playing thread
        # Said before the playing thread starts: before any message goes out.
        self.get_logger().info(
            f'playing {bag}: {len(self.publishers_by_topic)} topic(s), '
            f'{sum(t.count for t in self.source.topics.values())} messages, rate {self.rate:g}; '
            f'left out: {left_out(self.selection)}')
        commands = commands_played(self.selection)
        if commands:
            self.get_logger().warning(
                f'playing command topic(s) {", ".join(commands)}, as topics names them: a drive '
                'or controller that follows them may move the couch')
        self.thread = threading.Thread(target=self.play, name='couch-replay', daemon=True)
        self.thread.start()

    def _on_context_shutdown(self) -> None:
        self.running = False

    def _publish(self, publisher: Publisher, msg: object) -> None:
        if not publish_unless_shut_down(self, publisher, msg):
            raise _ShutDown

    def _wait_until(self, due: float, bag_ns_at: Callable[[float], int], next_ns: int) -> None:
        """Wait for ``due`` (monotonic s) with the pacer, publishing /clock meanwhile if asked.

        The clock meanwhile stops at ``next_ns``, the bag time of the message waited for: a
        sleep that overran (a loaded machine) would otherwise publish a time past that
        message's, and the clock would step back when it is played.
        """

        def idle(seconds: float) -> bool:
            if self.clock_pub is not None and seconds > CLOCK_PERIOD_S:
                time.sleep(CLOCK_PERIOD_S)
                now_ns = min(bag_ns_at(time.monotonic()), next_ns)
                self._publish(self.clock_pub, Clock(clock=time_from_ns(now_ns)))
            elif self.running:
                time.sleep(seconds)
            return self.running

        self.pacer.wait_until(int(due * 1e9), idle)

    def _wait_for_subscribers(self) -> None:
        """Return once every topic has ``min_subscribers``, or after ``wait_for_subscribers_s``."""
        deadline = time.monotonic() + self.wait_for_subscribers_s
        while self.running:
            short = [t for t, p in self.publishers_by_topic.items()
                     if p.get_subscription_count() < self.min_subscribers]
            if not short:
                return
            if time.monotonic() >= deadline:
                if self.wait_for_subscribers_s > 0.0:
                    self.get_logger().warning(
                        f'fewer than {self.min_subscribers} subscriber(s) after '
                        f'{self.wait_for_subscribers_s:g} s on {", ".join(short)}: playing anyway')
                return
            time.sleep(0.01)

    def play(self) -> None:
        self.realtime = make_process_realtime(self.realtime_request)
        for problem in self.realtime.problems:
            self.get_logger().warning(f'playing thread: {problem}')
        # Under SCHED_FIFO the sleep ends on time: an active wait there would take the core
        # from every other process, and did (a replay at 1.3 cores).
        spin_ns = 0 if self.realtime.priority else int(SPIN_BEFORE_S * 1e9)
        self.pacer = Pacer(PACER_PERIOD_NS, busy_wait_ns=spin_ns)
        try:
            self._wait_for_subscribers()
            first_ns = self.source.start_ns + int(self.offset_s * 1e9)
            delay_s = self.delay_s
            while self.running:
                stream = read_ahead(self.source.messages(), READ_AHEAD)
                try:
                    # The pass's clock starts once the first message is read: opening the bag
                    # and reading its first chunk took 6-10 ms, and its first messages were
                    # late by as much.
                    head = next(stream, None)
                    base = time.monotonic() + delay_s
                    self._play_pass(itertools.chain(() if head is None else (head,), stream),
                                    base, first_ns)
                finally:
                    stream.close()
                if not self.running:
                    return
                self.loops += 1
                if not self.loop:
                    break
                delay_s = 0.0
            self._wait_for_acks()
        except _ShutDown:
            self.stopped_by_shutdown = True
        except Exception as err:  # noqa: BLE001 - reported, and the process ends
            if self.context.ok():
                self.get_logger().fatal(f'replay failed: {err}')
            else:  # the context went down between a check and a publish: a stop
                self.stopped_by_shutdown = True
        finally:
            self.done = True
            self.publish_diagnostics()
            stats = self.lateness_stats()
            self._say(
                f'replay {"stopped" if self.stopped_by_shutdown or not self.context.ok() else "done"}: '
                f'{self.published} messages, {self.loops} pass(es), lateness p50 '
                f'{stats["p50_ms"]:.3f} ms, p99 {stats["p99_ms"]:.3f} ms, max {stats["max_ms"]:.3f} ms'
                f'; p99.9 {stats["p999_ms"]:.3f} ms, {int(stats["late_messages"])} more than '
                f'{LATE_S * 1e3:g} ms late; collector {self.collector.describe()}')
            if self.exit_when_done and not self.loop:
                self.context.try_shutdown()

    def _play_pass(self, messages: Iterator[tuple[int, str, str, bytes]], base: float,
                   first_ns: int) -> None:
        """Publish ``messages`` (one pass of the bag) each at its time after ``base``
        (monotonic s), from the bag's ``first_ns`` on; returns early on a stop."""
        def bag_ns_at(now: float) -> int:
            return first_ns + max(int((now - base) * self.rate * 1e9), 0)

        # Header stamps move by as much as the play start is after the bag's start.
        shift_ns = time.time_ns() + int((base - time.monotonic()) * 1e9) - first_ns
        for t_ns, topic, _msgtype, raw in messages:
            if not self.running:
                return
            if t_ns < first_ns:
                continue
            due = base + (t_ns - first_ns) * 1e-9 / self.rate
            self._wait_until(due, bag_ns_at, t_ns)
            if self.restamp and self.stamped[topic]:
                raw = restamp_cdr(raw, read_stamp_ns(raw) + shift_ns)
            if self.clock_pub is not None:
                self._publish(self.clock_pub, Clock(clock=time_from_ns(t_ns)))
            self._publish(self.publishers_by_topic[topic], raw)
            self.lateness_s.append(time.monotonic() - due)
            self.published += 1

    def _wait_for_acks(self) -> None:
        """Before the process ends: let reliable subscribers acknowledge the last messages."""
        for topic, publisher in self.publishers_by_topic.items():
            if self.running and not publisher.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT_S)):
                self.get_logger().warning(
                    f'{topic}: not every subscriber acknowledged the last messages within '
                    f'{ACK_TIMEOUT_S:g} s')

    def _say(self, text: str) -> None:
        """Log ``text``; after a stop signal (no context, so no /rosout) on stderr."""
        if self.context.ok():
            self.get_logger().info(text)
        else:
            print(f'couch_replay: {text}', file=sys.stderr, flush=True)

    def lateness_stats(self) -> dict[str, float]:
        """Publish lateness p50, p99, p99.9 and max, ms, and how many messages went out
        more than ``LATE_S`` after their time."""
        if not self.lateness_s:
            return {'p50_ms': 0.0, 'p99_ms': 0.0, 'p999_ms': 0.0, 'max_ms': 0.0, 'late_messages': 0.0}
        values = np.array(self.lateness_s) * 1e3
        p50, p99, p999 = np.percentile(values, [50, 99, 99.9])
        return {'p50_ms': float(p50), 'p99_ms': float(p99), 'p999_ms': float(p999),
                'max_ms': float(values.max()), 'late_messages': float(np.count_nonzero(values > LATE_S * 1e3))}

    def publish_diagnostics(self) -> None:
        stats = self.lateness_stats()
        values = {'published': str(self.published), 'loops': str(self.loops),
                  'done': str(self.done).lower(),
                  'left_out': left_out(self.selection),
                  'commands_played': ', '.join(commands_played(self.selection)) or 'none',
                  **{k: f'{v:.4f}' if k.endswith('_ms') else f'{v:.0f}' for k, v in stats.items()},
                  'realtime': self.realtime.describe() if self.realtime else 'starting',
                  'collector': self.collector.describe()}
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status_to_msg(Status(Level.OK, 'couch_replay',
                                             f'{self.published} published', 'bag', values))]
        publish_unless_shut_down(self, self.diag_pub, array)

    def destroy_node(self) -> None:
        self.running = False
        if self.thread.is_alive() and threading.current_thread() is not self.thread:
            self.thread.join(timeout=2.0)
        self.collector.uninstall()
        super().destroy_node()


def main(args: Sequence[str] | None = None) -> int:
    return run_node(ReplayNode, args, HELP)


if __name__ == '__main__':
    raise SystemExit(main())
