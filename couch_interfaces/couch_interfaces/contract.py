"""Each topic and service of the suite with its type and QoS, in one table."""

from __future__ import annotations

from dataclasses import dataclass

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped, PoseStamped, TransformStamped, Vector3Stamped
from rclpy.qos import QoSProfile
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger

from couch_interfaces import names, qos


@dataclass(frozen=True)
class TopicSpec:
    """A topic's name, message type and the QoS its publisher offers."""

    name: str
    msg_type: type
    qos: QoSProfile


TOPICS: dict[str, TopicSpec] = {
    spec.name: spec
    for spec in (
        TopicSpec(names.TOPIC_CORRECTION_REQUEST, TransformStamped, qos.COMMAND),
        TopicSpec(names.TOPIC_CORRECTION_STATUS, DiagnosticStatus, qos.LATCHED_STATUS),
        TopicSpec(names.TOPIC_SETPOINT, JointState, qos.COMMAND),
        TopicSpec(names.TOPIC_REFERENCE_POSE, PoseStamped, qos.COMMAND),
        TopicSpec(names.TOPIC_JOINT_STATES, JointState, qos.STATE),
        TopicSpec(names.TOPIC_TABLE_TOP_POSE, PoseStamped, qos.STATE),
        TopicSpec(names.TOPIC_TUMOR_POSITION, PointStamped, qos.STATE),
        TopicSpec(names.TOPIC_TRACKING_ERROR, Vector3Stamped, qos.STATE),
        TopicSpec(names.TOPIC_DIAGNOSTICS, DiagnosticArray, qos.STATE),
        TopicSpec(names.TOPIC_CLOCK, Clock, qos.STATE),
        # Command QoS: a late joiner never takes an old arm.
        TopicSpec(names.TOPIC_DRIVE_ARM, DiagnosticStatus, qos.COMMAND),
    )
}

SERVICES: dict[str, type] = {
    names.SERVICE_ENABLE: SetBool,
    names.SERVICE_STOP: Trigger,
    names.SERVICE_ESTOP: Trigger,
    names.SERVICE_RESET: Trigger,
    names.SERVICE_DRIVE_STOP: Trigger,
    names.SERVICE_DRIVE_ESTOP: Trigger,
    names.SERVICE_DRIVE_RESET: Trigger,
}
