"""CouchNode: the suite's publishers and subscriptions carry no QoS event handlers unless a
caller asks for one, and every node of the suite is one."""

from __future__ import annotations

import ast
from pathlib import Path

from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from std_msgs.msg import String

from couch_interfaces.node_support import CouchNode

ROOT = Path(__file__).resolve().parents[1]


def test_endpoints_have_no_event_handlers_unless_asked_for(ros_node: CouchNode) -> None:
    plain_pub = ros_node.create_publisher(String, 'couch_test/a', 10)
    plain_sub = ros_node.create_subscription(String, 'couch_test/a', lambda m: None, 10)
    assert plain_pub.event_handlers == [] and plain_sub.event_handlers == []
    # rclpy's Node would have given each two (incompatible QoS, incompatible type).
    asked_pub = ros_node.create_publisher(
        String, 'couch_test/b', 10,
        event_callbacks=PublisherEventCallbacks(incompatible_qos=lambda e: None))
    asked_sub = ros_node.create_subscription(
        String, 'couch_test/b', lambda m: None, 10,
        event_callbacks=SubscriptionEventCallbacks(incompatible_qos=lambda e: None))
    assert len(asked_pub.event_handlers) >= 1 and len(asked_sub.event_handlers) >= 1
    # The node's own endpoints (parameter events) go through it too.
    assert all(p.event_handlers == [] for p in ros_node.publishers if p is not asked_pub)


def test_every_node_class_of_the_suite_is_a_couch_node() -> None:
    found = []
    for path in ROOT.glob('couch_*/couch_*/**/*.py'):
        for node in ast.walk(ast.parse(path.read_text(encoding='utf-8'))):
            if isinstance(node, ast.ClassDef) and node.name != 'CouchNode':
                bases = {b.id for b in node.bases if isinstance(b, ast.Name)}
                if bases & {'Node', 'CouchNode'}:
                    found.append((path.name, node.name, 'CouchNode' in bases))
    assert len(found) >= 9, found
    assert all(ok for *_, ok in found), [f for f in found if not f[2]]


def test_a_thread_that_publishes_while_the_node_is_destroyed_stops_quietly() -> None:
    """A node's thread that did not stop within destroy_node()'s wait (a busy machine) finds
    its publisher destroyed: publish_unless_shut_down says so (False) instead of raising
    InvalidHandle, while a publish on a live node still goes out and a real failure still
    raises."""
    import os

    import pytest
    import rclpy

    from couch_interfaces.node_support import publish_unless_shut_down

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(os.environ['ROS_DOMAIN_ID']))
    try:
        node = CouchNode('couch_test_destroyed', context=context)
        pub = node.create_publisher(String, 'couch_test/destroyed', 10)
        assert publish_unless_shut_down(node, pub, String(data='up'))
        with pytest.raises(TypeError):  # not a String: a failure of the caller's
            publish_unless_shut_down(node, pub, 42)
        node.destroy_node()
        assert node.destroying
        assert publish_unless_shut_down(node, pub, String(data='late')) is False
    finally:
        rclpy.try_shutdown(context=context)


def test_a_report_goes_out_when_a_new_subscriber_matches(ros_node: CouchNode,
                                                         spin_until: object) -> None:
    """A drive's state report reaches a controller that starts after the drive at once
    (the controller waits for it before resetting the drive), not at the next periodic
    report; once per new subscriber, not on every poll."""
    pub = ros_node.create_publisher(String, 'couch_test/reports', 10)
    reports: list[int] = []
    ros_node.report_to_new_subscribers(pub, lambda: reports.append(1), period_s=0.02)
    assert not spin_until(ros_node, lambda: bool(reports), 0.2)  # nobody listens yet
    ros_node.create_subscription(String, 'couch_test/reports', lambda m: None, 10)
    assert spin_until(ros_node, lambda: len(reports) == 1, 5.0)
    assert not spin_until(ros_node, lambda: len(reports) > 1, 0.3)  # the count stays
    ros_node.create_subscription(String, 'couch_test/reports', lambda m: None, 10)
    assert spin_until(ros_node, lambda: len(reports) == 2, 5.0)
