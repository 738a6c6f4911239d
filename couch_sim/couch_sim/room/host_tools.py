"""Small ROS 2 processes for the two-host test bed (``couch_sim.room.two_hosts``): each runs
on one simulated host and reports on stdout, one line per event, for a test or a benchmark
to read.

    python -m couch_sim.room.host_tools count TOPIC SECONDS
        prints ``count N`` every 0.1 s: the JointState messages received on TOPIC
    python -m couch_sim.room.host_tools publish TOPIC SECONDS
        publishes an empty JointState on TOPIC at 100 Hz
    python -m couch_sim.room.host_tools operator SECONDS [--correction-mm X Y Z] [--release-first]
                                                 [--press-again] [--priority 35]
        the operator's pendant: holds /couch/enable (a true every 0.1 s) for SECONDS and
        prints each answer that differs from the last (``enable ok|refused|unreachable
        MESSAGE``); with ``--correction-mm`` it requests that correction once the enable is
        taken; with ``--release-first`` it sends a false before its first true (a new press);
        with ``--press-again`` it lets go and presses again after a refusal for a lapse (a
        person at the pendant). It runs at SCHED_FIFO 35 where allowed, as the demo's operator
    python -m couch_sim.room.host_tools rogue SECONDS
        a rogue: for SECONDS publishes setpoints 2 mm from the couch's zero, reference
        poses 2 mm up, arms signed with the room key (when it can read one) naming every
        drive, and calls the drive's stop, e-stop and reset services; prints what it
        reached (``reached SERVICE`` / ``unreachable SERVICE``) and ``rogue done``

They take the environment they are given: on a bed's host, ``RoomHosts.environment``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from couch_interfaces.drive_arm import ArmStream


def _say(text: str) -> None:
    print(text, flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='python -m couch_sim.room.host_tools')
    sub = parser.add_subparsers(dest='tool', required=True)
    for name in ('count', 'publish'):
        tool = sub.add_parser(name)
        tool.add_argument('topic')
        tool.add_argument('seconds', type=float)
    operator = sub.add_parser('operator')
    operator.add_argument('seconds', type=float)
    operator.add_argument('--correction-mm', type=float, nargs=3)
    operator.add_argument('--release-first', action='store_true')
    operator.add_argument('--press-again', action='store_true',
                          help='when a refresh is refused for a lapse of the enable, let go '
                          'and press again (a person at the pendant; without it, the lapse holds)')
    operator.add_argument('--subscribers', type=int, default=1,
                          help='request the correction once this many subscribe to it (the '
                          'controller; 2 with a recorder, which records it then)')
    operator.add_argument('--priority', type=int, default=35,
                          help='SCHED_FIFO priority where allowed (0: the default policy); a '
                          "pendant's switch is not delayed by a busy computer")
    rogue = sub.add_parser('rogue')
    rogue.add_argument('seconds', type=float)
    args = parser.parse_args(argv)

    import rclpy

    from couch_interfaces.node_support import CouchNode, init_ros

    init_ros()
    node = CouchNode(f'couch_host_{args.tool}')
    try:
        return {'count': _count, 'publish': _publish, 'operator': _operator,
                'rogue': _rogue}[args.tool](node, args)
    except KeyboardInterrupt:  # stopped by its test or benchmark (SIGINT)
        _say(f'{args.tool} stopped')
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def _spin(node: Any, seconds: float, each: Any = None) -> None:
    from couch_interfaces.node_support import spin_until

    spin_until(node, lambda: False, seconds, 0.02, each)


def _count(node: Any, args: argparse.Namespace) -> int:
    from sensor_msgs.msg import JointState

    from couch_interfaces import qos

    received = [0]

    def on_message(_: JointState) -> None:
        received[0] += 1

    node.create_subscription(JointState, args.topic, on_message, qos.STATE)
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        _spin(node, 0.1)
        _say(f'count {received[0]}')
    return 0


def _publish(node: Any, args: argparse.Namespace) -> int:
    from sensor_msgs.msg import JointState

    from couch_interfaces import qos

    publisher = node.create_publisher(JointState, args.topic, qos.STATE)
    node.create_timer(0.01, lambda: publisher.publish(JointState()))
    _spin(node, args.seconds)
    return 0


def _operator(node: Any, args: argparse.Namespace) -> int:
    import numpy as np
    from geometry_msgs.msg import TransformStamped
    from std_srvs.srv import SetBool

    from couch_interfaces import names, qos
    from couch_interfaces.conversions import StampedTransform, transform_to_msg
    from couch_interfaces.realtime import RealtimeRequest, make_process_realtime
    from couch_kinematics.poses import pose_from_correction

    if args.priority:
        for problem in make_process_realtime(RealtimeRequest(priority=args.priority)).problems:
            _say(f'operator: {problem}')
    enable = node.create_client(SetBool, names.SERVICE_ENABLE)
    requests = node.create_publisher(TransformStamped, names.TOPIC_CORRECTION_REQUEST,
                                     qos.COMMAND)
    state: dict[str, Any] = {'last': '', 'taken': False, 'sent': not args.correction_mm, 'pending': None,
             'released': not args.release_first, 'next_s': 0.0}

    def answer(future: Any, on: bool) -> None:
        state['pending'] = None
        result = future.result()
        line = f'enable {"ok" if result.success else "refused"} {result.message}'
        if line.split(' until ')[0] != state['last'].split(' until ')[0]:
            _say(line)
        state['last'] = line
        state['taken'] = state['taken'] or (result.success and on)
        if args.press_again and not result.success and 'lapsed' in result.message:
            state['released'] = False  # the next call is a false, then a press

    def each() -> None:
        now = time.monotonic()
        if (state['taken'] and not state['sent']
                and requests.get_subscription_count() >= args.subscribers):
            pose = pose_from_correction(np.asarray(args.correction_mm) * 1e-3, np.zeros(3))
            stamp_ns = node.get_clock().now().nanoseconds
            requests.publish(transform_to_msg(StampedTransform.from_matrix(pose, stamp_ns)))
            state['sent'] = True
            _say('correction requested')
        if now < state['next_s'] or state['pending'] is not None:
            if state['pending'] is not None and now > state['next_s'] + 1.0:
                state['pending'] = None  # an answer lost with the link
                if state['last'] != 'enable unreachable':
                    _say('enable unreachable')
                    state['last'] = 'enable unreachable'
            return
        if not enable.service_is_ready():
            if state['last'] != 'enable unreachable':
                _say('enable unreachable')
                state['last'] = 'enable unreachable'
            state['next_s'] = now + 0.1
            return
        on = state['released']
        state['released'] = True
        future = enable.call_async(SetBool.Request(data=on))
        future.add_done_callback(lambda done, on=on: answer(done, on))
        state['pending'] = future
        state['next_s'] = now + 0.1

    _spin(node, args.seconds, each)
    if enable.service_is_ready():
        enable.call_async(SetBool.Request(data=False))
        _spin(node, 0.2)
    _say('operator done')
    return 0


def _rogue(node: Any, args: argparse.Namespace) -> int:
    import os

    import numpy as np
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger

    from couch_interfaces import names, qos
    from couch_interfaces.conversions import JointSample, joint_state_to_msg

    joints = names.joint_names(names.CouchModel.HEXAPOD)
    setpoints = node.create_publisher(JointState, names.TOPIC_SETPOINT, qos.COMMAND)
    poses = node.create_publisher(PoseStamped, names.TOPIC_REFERENCE_POSE, qos.COMMAND)
    services = {name: node.create_client(Trigger, name)
                for name in (names.SERVICE_DRIVE_RESET, names.SERVICE_DRIVE_STOP,
                             names.SERVICE_DRIVE_ESTOP)}
    signer = _rogue_signer(node, [setpoints, poses])
    reached: set[str] = set()

    def each() -> None:
        stamp_ns = node.get_clock().now().nanoseconds
        setpoints.publish(joint_state_to_msg(JointSample(joints, np.full(len(joints), 0.002),
                                                         stamp_ns=stamp_ns)))
        pose = PoseStamped()
        pose.header.frame_id = names.FRAME_ROOM
        pose.header.stamp.sec, pose.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        pose.pose.position.z = 0.002
        pose.pose.orientation.w = 1.0
        poses.publish(pose)
        if signer is not None:
            signer.arm(names.DRIVE_NODES, press=signer.sent + 1)
        for name, client in services.items():
            if client.service_is_ready() and name not in reached:
                reached.add(name)
                client.call_async(Trigger.Request())
                _say(f'reached {name}')

    _spin(node, args.seconds, each)
    for name in services:
        if name not in reached:
            _say(f'unreachable {name}')
    _say(f'rogue done (room key {"read" if signer else "not readable"}, pid {os.getpid()})')
    return 0


def _rogue_signer(node: Any, publishers: list[Any]) -> ArmStream | None:
    """Arms signed with the room key, as a controller's, if this process can read the key
    (a rogue that has it is the worst case: only the network keeps it from the drives)."""
    from couch_interfaces.drive_arm import ArmStream, read_room_key

    try:
        key = read_room_key()
    except Exception:  # noqa: BLE001 - a rogue without the key still publishes the rest
        return None
    return ArmStream(node, key, publishers)


if __name__ == '__main__':
    sys.exit(main())
