"""QoS profiles of the suite's topics.

- Commands (setpoints, correction requests, pose references): reliable, keep last 10,
  volatile. A late-joining receiver must not act on an old command.
- High-rate state (joint states, table-top pose, tumour position, tracking error):
  published reliable, keep last 100, so that a recorder that asks for reliable delivery gets
  every sample, while a best-effort subscriber (``STATE_BEST_EFFORT``) also matches and
  only ever sees the newest samples. A node that acts on the couch's present state (the
  controller, the imaging node) subscribes with ``STATE_LATEST``: reliable, keep last 2, so
  that when it falls behind (a busy machine) it takes the newest sample instead of working
  through a backlog of old ones.
- Latched status (correction status, the plant's state): reliable, transient local,
  keep last 1, so that a late operator console sees the current status.
"""

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

COMMAND = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    liveliness=LivelinessPolicy.AUTOMATIC,
)

STATE = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    liveliness=LivelinessPolicy.AUTOMATIC,
)

STATE_LATEST = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=2,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    liveliness=LivelinessPolicy.AUTOMATIC,
)
STATE_BEST_EFFORT = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
    liveliness=LivelinessPolicy.AUTOMATIC,
)

LATCHED_STATUS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    liveliness=LivelinessPolicy.AUTOMATIC,
)
