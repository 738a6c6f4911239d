"""``couch_state_relay``: the couch's state for the other host of a two-host room.

On the couch host of a room on two hosts (``couch_interfaces.hosts``), the drive's
participant is bound to the loopback interface: nothing from the network reaches it, and
nothing it publishes leaves the host. This node, on the couch host and on the network,
republishes what the console needs of the drive, one way: ``/couch/joint_states`` on
``/couch/relayed/joint_states`` and ``/couch/table_top_pose`` on
``/couch/relayed/table_top_pose`` (the console's nodes subscribe to those, remapped: the
imaging's view of the table top). Under other names, so that the couch host's own nodes
(the controller, the recorder), which receive the drive's topics directly, never get a
message twice. It subscribes to nothing else and serves nothing: it is no way in.

The messages pass as they are (serialized, not decoded). ``/diagnostics`` reports, each
second, how many of each it relayed and the age of the last.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.publisher import Publisher
from sensor_msgs.msg import JointState

from couch_interfaces import names, qos
from couch_interfaces.conversions import Level, Status, status_to_msg
from couch_interfaces.hosts import RELAYED_PREFIX
from couch_interfaces.node_support import CouchNode, declare_parameters, run_node
from couch_interfaces.params import NodeHelp, ParameterSpec

#: The drive's topics the console needs, each with its message type.
RELAYED = ((names.TOPIC_JOINT_STATES, JointState), (names.TOPIC_TABLE_TOP_POSE, PoseStamped))


def relayed_name(topic: str) -> str:
    """The name under which ``topic`` reaches the other host."""
    return RELAYED_PREFIX + topic.removeprefix('/couch')


#: It has none: it relays what it is given, as it is.
PARAMETERS: tuple[ParameterSpec, ...] = ()

HELP = NodeHelp(
    'couch_state_relay',
    'On the couch host of a room on two hosts: republishes the drive\'s /couch/joint_states '
    'and /couch/table_top_pose on /couch/relayed/joint_states and '
    '/couch/relayed/table_top_pose for the console (the drive itself is bound to the '
    'loopback interface). One way: it subscribes to nothing else and serves nothing. '
    'Reports its counts on /diagnostics each second.',
    PARAMETERS,
    'couch_state_relay',
)


class StateRelay(CouchNode):
    def __init__(self) -> None:
        super().__init__('couch_state_relay')
        declare_parameters(self, PARAMETERS)
        self.counts = {topic: 0 for topic, _ in RELAYED}
        self.last_s: dict[str, float] = {}
        for topic, kind in RELAYED:
            out = self.create_publisher(kind, relayed_name(topic), qos.STATE)
            self.create_subscription(kind, topic, self._forward(topic, out), qos.STATE,
                                     raw=True)
        self.diag_pub = self.create_publisher(DiagnosticArray, names.TOPIC_DIAGNOSTICS,
                                              qos.STATE)
        self.create_timer(1.0, self.report)

    def _forward(self, topic: str, out: Publisher) -> Callable[[bytes], None]:
        def forward(data: bytes) -> None:
            out.publish(data)
            self.counts[topic] += 1
            self.last_s[topic] = time.monotonic()
        return forward

    def report(self) -> None:
        now = time.monotonic()
        values = {}
        for topic, count in self.counts.items():
            key = topic.rsplit('/', 1)[-1]
            values[f'{key}_relayed'] = str(count)
            last = self.last_s.get(topic)
            values[f'{key}_age_s'] = 'never' if last is None else f'{now - last:.3f}'
        quiet = [t for t in self.counts if t not in self.last_s or now - self.last_s[t] > 1.0]
        level, message = ((Level.WARN, 'nothing from the drive for 1 s on ' + ', '.join(quiet))
                          if quiet else (Level.OK, 'relaying the drive\'s state'))
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status_to_msg(Status(level, self.get_name(), message, values=values))]
        self.diag_pub.publish(array)


def main(args: Sequence[str] | None = None) -> int:
    return run_node(StateRelay, args, HELP)


if __name__ == '__main__':
    raise SystemExit(main())
