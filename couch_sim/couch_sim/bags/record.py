"""``couch_record``: record topics to a rosbag2 bag, crash-tolerant, without deserializing.

    couch_record --ros-args -p output:=room_bag [-p storage:=mcap|sqlite3]
                 [-p topics:="['/couch/joint_states', ...]"] [-p all_topics:=true]
                 [-p split_duration_s:=0.9] [-p split_size_mb:=0.0]

Subscribes with ``raw=True`` and writes the CDR bytes as received, stamped with the receive
time, with each topic's type, message definition (from rosbags' Jazzy typestore) and the
QoS its publishers offer in the metadata. Topics are looked up every
``discovery_period_s``, so topics that appear later are recorded from then on. By default it
records every topic of the suite's contract; ``all_topics`` records every topic of the graph
whose type rosbags knows. The bag is written in closed splits of ``split_duration_s``
(``couch_sim.bags.storage.SplitBagWriter``), closed by a check every 0.1 s when no message comes:
a SIGKILL loses at most the last second. Counts, lost
messages (the middleware's message-lost events) and file sizes go to ``/diagnostics``
every second.

A failed write (no space left, an I/O error, the bag folder removed: any
``BagWriteError``) stops the recording at once: an ERROR line with the path and the reason,
the bag closed with what its closed files hold (``metadata.yaml`` counts exactly those),
``/diagnostics`` at ERROR with the messages received, recorded and lost for
``FAILURE_REPORT_S``, then the last line (``record_watch.final_line``) and exit status
``EXIT_WRITE_FAILED`` (3). Every second it also estimates how long the free space of the
bag's file system lasts at the present write rate, and warns (log and ``/diagnostics``)
when that is under ``warn_minutes_left``.
"""

from __future__ import annotations

import functools
import importlib
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import InvalidHandle
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.subscription import Subscription
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

from couch_interfaces import contract, names, qos
from couch_interfaces.conversions import Level, Status, status_to_msg
from couch_interfaces.errors import ContractError
from couch_interfaces.node_support import CouchNode, declare_parameters, run_node
from couch_interfaces.params import NodeHelp, ParameterSpec
from couch_interfaces.realtime import (
    make_process_realtime,
    realtime_parameters,
    request_from_parameters,
    set_process_nice,
)
from couch_sim.bags.record_watch import EXIT_WRITE_FAILED, FreeSpaceTrend, final_line
from couch_sim.bags.storage import STORAGES, SplitBagWriter, error_reason
from couch_sim.errors import BagError, BagWriteError

#: Subscription queue depth: at 1 kHz this is a second of slack for the executor.
DEPTH = 1000
#: After a failed write, how long the recorder goes on publishing its ERROR status (every
#: 0.25 s) before it exits, s: a monitor that samples /diagnostics sees it.
FAILURE_REPORT_S = 1.0


def message_class(msgtype: str) -> type:
    """The rclpy message class of ``pkg/msg/Name``."""
    package, kind, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{package}.{kind}'), name)


def _qos_time(duration: object) -> QosTime:
    ns = int(getattr(duration, 'nanoseconds', 0))
    return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)


def offered_qos(profile: QoSProfile) -> Qos:
    """A publisher's QoS profile as rosbags writes it into the metadata."""
    return Qos(QosHistory(int(profile.history)), int(profile.depth),
               QosReliability(int(profile.reliability)), QosDurability(int(profile.durability)),
               _qos_time(profile.deadline), _qos_time(profile.lifespan),
               QosLiveliness(int(profile.liveliness)), _qos_time(profile.liveliness_lease_duration),
               bool(profile.avoid_ros_namespace_conventions))


def _topic_name_problem(topic: str) -> str | None:
    """None for '' or an absolute topic name: the graph's names are absolute, so a relative
    one would never be recorded."""
    return None if not topic or topic.startswith('/') else 'a relative name is never recorded'


PARAMETERS = (
    ParameterSpec('output', '', 'bag folder to create (empty: out/bags/couch_YYYYmmdd_HHMMSS '
                  'below the working directory)'),
    ParameterSpec('storage', 'mcap', 'storage plugin of the bag', choices=tuple(STORAGES)),
    ParameterSpec('topics', ('',), 'topics to record (empty: every topic of the suite\'s '
                  'contract)', check=_topic_name_problem, allowed='empty or an absolute name'),
    ParameterSpec('all_topics', False, 'record every topic of the graph whose type rosbags '
                  'knows'),
    ParameterSpec('split_duration_s', 0.9, 'close a split of the bag this often', unit='s',
                  exclusive_minimum=0.0),
    ParameterSpec('split_size_mb', 0.0, 'close a split at this size (0: off)', unit='MB',
                  minimum=0.0),
    ParameterSpec('discovery_period_s', 0.5, 'look for new topics this often', unit='s',
                  exclusive_minimum=0.0),
    ParameterSpec('warn_minutes_left', 5.0, 'warn (log, /diagnostics WARN) when the free '
                  'space of the bag\'s file system lasts less than this at the present write '
                  'rate (0: never)', unit='min', minimum=0.0),
    # A recorder that a busy machine preempts loses messages: best-effort samples that
    # arrive while it waits for a core are dropped by the middleware, whatever the queue.
    # It needs its share of the cores, not deadlines: a nice value below 0 gives it that
    # against ordinary processes without taking time from the real-time loops.
    ParameterSpec('nice', 0, 'nice value of the process, -20 (most favoured) to 19; below '
                  '0 needs the privilege (refused with one warning)', minimum=-20, maximum=19),
    *realtime_parameters('recorder (the executor and the middleware\'s threads)'),
)

HELP = NodeHelp(
    'couch_record',
    'Records topics to a rosbag2 bag without deserializing: the CDR bytes as received, '
    'stamped with the receive time, with each topic\'s type, message definition and offered '
    'QoS in the metadata. Topics that appear later are recorded from then on. The bag is '
    'written in closed splits, so a SIGKILL loses at most the last second; counts, lost '
    'messages and file sizes go to /diagnostics every second. A failed write (disk full, '
    'I/O error, bag folder removed) stops the recording: an ERROR with the path and the '
    'reason, the bag closed with what it holds, the counts received, recorded and lost, '
    f'and exit status {EXIT_WRITE_FAILED}. It warns when the free space lasts less than '
    'warn_minutes_left at the present write rate.',
    PARAMETERS,
    'couch_record --ros-args -p output:=room_bag -p storage:=sqlite3',
)


class RecorderNode(CouchNode):
    def __init__(self) -> None:
        super().__init__('couch_record')
        p = declare_parameters(self, PARAMETERS)
        output, storage = p['output'], p['storage']
        topics = list(p['topics'])
        self.all_topics = bool(p['all_topics'])
        split_s = float(p['split_duration_s'])
        split_mb = float(p['split_size_mb'])
        period = float(p['discovery_period_s'])
        if not output:
            default = Path('out') / 'bags' / time.strftime('couch_%Y%m%d_%H%M%S')
            default.parent.mkdir(parents=True, exist_ok=True)
            output = str(default)
        self.wanted = {t for t in topics if t} or set(contract.TOPICS)
        try:
            self.writer = SplitBagWriter(output, storage, split_s, int(split_mb * 1e6))
        except BagError as err:
            raise ContractError(str(err)) from err
        self.output = Path(output)
        for note in self.writer.notes:
            self.get_logger().warning(f'recorder: {note}')
        self.lost: dict[str, int] = {}
        self.subscriptions_by_topic: dict[str, Subscription] = {}
        self.write_errors = 0
        self.largest_batch = 0  # the most messages of a topic taken in one callback
        #: The failed write the recording stopped at.
        self.failure: BagWriteError | None = None
        self.warn_minutes_left = float(p['warn_minutes_left'])
        self.space = FreeSpaceTrend()
        self.space_problem: str | None = None  # a warning, or why free space is unknown
        self.diag_pub = self.create_publisher(DiagnosticArray, names.TOPIC_DIAGNOSTICS, qos.STATE)
        self.discovery_timer = self.create_timer(period, self.discover)
        self.split_timer = self.create_timer(0.1, self.split_if_due)
        self.create_timer(1.0, self.each_second)
        self.realtime = make_process_realtime(request_from_parameters(p))
        for problem in self.realtime.problems:
            self.get_logger().warning(f'recorder: {problem}')
        self.nice = set_process_nice(int(p['nice']))
        if self.nice != int(p['nice']):
            self.get_logger().warning(f'recorder: nice {p["nice"]} refused; it runs at {self.nice}')
        self.discover()
        self.get_logger().info(f'recording to {self.output} ({storage}, splits of {split_s:g} s)')

    def discover(self) -> None:
        for topic, types in self.get_topic_names_and_types():
            if topic in self.subscriptions_by_topic:
                continue
            if not self.all_topics and topic not in self.wanted:
                continue
            msgtype = types[0]
            publishers = self.get_publishers_info_by_topic(topic)
            if not publishers:
                continue
            offered = [p.qos_profile for p in publishers]
            try:
                cls = message_class(msgtype)
                self.writer.add_topic(topic, msgtype, [offered_qos(p) for p in offered])
            except BagWriteError as err:
                self.stop_recording(err)
                return
            except (BagError, ImportError, AttributeError, ValueError) as err:
                self.get_logger().warning(f'not recording {topic}: {err}', once=True)
                continue
            reliable = all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
            latched = all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
            profile = QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=DEPTH,
                reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)
            self.lost[topic] = 0
            events = SubscriptionEventCallbacks(
                message_lost=functools.partial(self._on_lost, topic))
            self.subscriptions_by_topic[topic] = self.create_subscription(
                cls, topic, functools.partial(self._on_message, topic), profile, raw=True,
                event_callbacks=events)
            self.get_logger().info(f'recording {topic} ({msgtype})')

    def _on_lost(self, topic: str, info: object) -> None:
        self.lost[topic] = int(getattr(info, 'total_count', self.lost[topic] + 1))

    def _on_message(self, topic: str, raw: bytes) -> None:
        """Write the message the executor took, and every one that waits behind it on the
        same subscription.

        rclpy's executor hands over one message per wait of its wait set, and on this
        2-core machine a wait cost the node about a millisecond: at the room's 300 and more
        messages a second, with a split every 0.9 s, the recorder fell seconds behind and
        its 1 000-deep queues overflowed (it recorded half the joint states of a demo). The
        queue is drained here with the subscription's own take, as the executor takes.
        """
        if not self._write(topic, raw):
            return
        subscription = self.subscriptions_by_topic[topic]
        batch = 1
        try:
            while batch < DEPTH:
                with subscription.handle:
                    taken = subscription.handle.take_message(subscription.msg_type, True)
                if taken is None:
                    break
                batch += 1
                if not self._write(topic, taken[0]):
                    break
        except InvalidHandle:
            pass  # destroyed meanwhile (a stop)
        # How far behind the recorder fell at worst, in messages of one topic (diagnostics).
        self.largest_batch = max(self.largest_batch, batch)

    def _write(self, topic: str, raw: bytes) -> bool:
        """Write one message; False once the recording has stopped (this message, if it came
        after the failure or is the one that failed, is counted as lost)."""
        if self.failure is not None:
            return False
        try:
            self.writer.write(topic, self.get_clock().now().nanoseconds, raw)
        except BagWriteError as err:
            self.stop_recording(err)
            return False
        return True

    def split_if_due(self) -> None:
        try:
            self.writer.maybe_split(self.get_clock().now().nanoseconds)
        except BagWriteError as err:
            self.stop_recording(err)

    def stop_recording(self, err: BagWriteError) -> None:
        """Stop at the first failed write, as a database does: say so with the path and the
        reason, take no more messages, close the bag with what it holds, report the counts
        at ERROR for FAILURE_REPORT_S, then end the process with EXIT_WRITE_FAILED."""
        if self.failure is not None:
            return
        self.failure = err
        self.write_errors += 1
        log = self.get_logger()
        log.error(f'recording stopped: write failed: {err}')
        for subscription in self.subscriptions_by_topic.values():
            self.destroy_subscription(subscription)  # nothing more is received, so lost
        self.discovery_timer.cancel()
        self.split_timer.cancel()
        self.writer.close()  # after a failure it raises nothing more: notes say the rest
        for note in self.writer.notes:
            log.error(f'recorder: {note}')
        w = self.writer
        log.error(f'recording stopped: {w.received_messages} messages received, '
                  f'{w.recorded_messages} recorded in {self.output} (metadata.yaml counts '
                  f'them), {w.lost_messages} lost; exiting with status {EXIT_WRITE_FAILED}')
        self.publish_diagnostics()
        ends = time.monotonic() + FAILURE_REPORT_S

        def report() -> None:
            self.publish_diagnostics()
            if time.monotonic() >= ends:
                self.finish(EXIT_WRITE_FAILED)
        self.create_timer(0.25, report)

    def each_second(self) -> None:
        if self.failure is None:
            self.watch_space()
        self.publish_diagnostics()

    def watch_space(self) -> None:
        """Sample the free space of the bag's file system (the folder it is in, where the
        split being written lives too), and warn when it lasts less than warn_minutes_left."""
        try:
            free = shutil.disk_usage(self.output.parent).free
        except OSError as err:
            self.space_problem = f'free space unknown: {error_reason(err)}'
            self.get_logger().warning(f'recorder: {self.space_problem}',
                                      throttle_duration_sec=30.0)
            return
        self.space.add(time.monotonic(), free, self.writer.stats.bytes_written)
        self.space_problem = self.space.warning(self.warn_minutes_left)
        if self.space_problem is not None:
            self.get_logger().warning(f'recorder: {self.output.parent}: {self.space_problem}',
                                      throttle_duration_sec=10.0)

    def file_bytes(self) -> int:
        try:
            return sum(p.stat().st_size for p in self.output.iterdir() if p.is_file())
        except OSError:
            return 0  # the folder is gone (a failure says so)

    def publish_diagnostics(self) -> None:
        w = self.writer
        stats = w.stats
        lost = sum(self.lost.values())
        values = {'bag': str(self.output), 'files': str(len(stats.files)),
                  'bytes_on_disk': str(self.file_bytes()), 'lost': str(lost),
                  'write_errors': str(self.write_errors), 'largest_batch': str(self.largest_batch),
                  'received': str(w.received_messages), 'recorded': str(w.recorded_messages),
                  'lost_write': str(w.lost_messages),
                  'free_bytes': str(self.space.free_bytes if self.space.free_bytes is not None
                                    else ''),
                  'realtime': self.realtime.describe(),
                  'nice': str(self.nice)}
        rate = self.space.rate_bytes_per_s()
        if rate is not None:
            values['write_rate_bytes_per_s'] = f'{rate:.0f}'
        for topic, count in stats.messages.items():
            values[f'count{topic}'] = str(count)
        for topic, count in self.lost.items():
            if count:
                values[f'lost{topic}'] = str(count)
        if self.failure is not None:
            level = Level.ERROR
            values['failure'] = str(self.failure)
            message = (f'recording failed: {self.failure}; {w.received_messages} received, '
                       f'{w.recorded_messages} recorded, {w.lost_messages} lost')
        else:
            level = Level.WARN if lost or self.write_errors or self.space_problem else Level.OK
            message = f'{w.received_messages} messages, {lost} lost'
            if self.space_problem:
                values['space'] = self.space_problem
                message += f'; {self.space_problem}'
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status_to_msg(Status(level, 'couch_record', message, 'bag', values))]
        self.diag_pub.publish(array)

    def destroy_node(self) -> None:
        try:
            self.writer.close()
        except BagWriteError as err:  # the last split failed: the same as any failed write
            self.failure = err
            self.write_errors += 1
            print(f'couch_record: recording stopped: write failed: {err}', file=sys.stderr)
            for note in self.writer.notes:
                print(f'couch_record: {note}', file=sys.stderr)
        w = self.writer
        # The context may be shut down already (SIGINT): stderr, not the ROS log.
        if self.failure is not None:
            self.exit_status = EXIT_WRITE_FAILED
            print(final_line(str(self.failure), w.received_messages, w.recorded_messages,
                             w.lost_messages, str(self.output)), file=sys.stderr, flush=True)
        else:
            print(f'couch_record: bag closed: {self.output} ({w.recorded_messages} messages)',
                  file=sys.stderr, flush=True)
        super().destroy_node()


def main(args: Sequence[str] | None = None) -> int:
    return run_node(RecorderNode, args, HELP)


if __name__ == '__main__':
    raise SystemExit(main())
