"""``couch_send_setpoint``: move named joints of the couch and, optionally, wait for them.

Reads the current joint states, replaces the joints named on the command line, publishes
the full setpoint on ``/couch/setpoint`` and, with ``--wait``, waits until every joint is
within tolerance, printing the residuals. Positions are given in mm or degrees
(``--joint-mm base_leg_1=5``, ``--joint-deg turntable=2``) or in SI (``--joint NAME=VALUE``,
m or rad).

With ``--wait``, a setpoint that no joint has answered within ``--resend-s`` (1 s) is sent
again with a fresh stamp, until the couch moves or the timeout passes. A couch refuses a
setpoint older than its ``max_command_age_s`` when it takes it, and a couch process still
starting, or held up on a loaded machine, may take the first one too late; a setpoint is
absolute, so sending it again cannot move the couch further than once. It is never sent
again once any drive on ``/diagnostics`` has reported a state other than running (an e-stop,
a stop, a fault) since the client started: after a reset the couch must not move on a copy
nobody sent after it.

A drive follows setpoints only while it is armed (``couch_interfaces.arming``): the client
arms the drives under the room key (``--room-key-file``, else ``$COUCH_ROOM_KEY_FILE``, else
``~/.config/couch/room_key``) for as long as it runs, as a controller would, and a drive
already armed by another (a controller whose enable is held) refuses it. Without ``--wait``
it stays until a joint answered (or ``--timeout-s``): a dynamic couch brakes to rest once
its arm ends, so a move of more than a moment needs ``--wait``.

Exit status: 0 on success, 1 when the couch does not answer or settle in time, 2 for
invalid input (nothing is published then).
"""

from __future__ import annotations

import argparse
import math
import sys
import textwrap
import time
from collections.abc import Callable, Sequence

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState

from couch_controller.errors import SetpointError as SetpointError  # where it was defined
from couch_interfaces import names, qos
from couch_interfaces.arming import ended_text
from couch_interfaces.conversions import (
    JointSample,
    joint_state_from_msg,
    joint_state_to_msg,
    status_from_msg,
)
from couch_interfaces.drive_arm import ArmStream, read_room_key
from couch_interfaces.errors import ContractError
from couch_interfaces.node_support import CouchNode, init_ros, log_environment, spin_until
from couch_interfaces.realtime import add_operator_priority_argument, make_operator_realtime

#: What --help says it does, and its example command line.
_SUMMARY = (
    'Reads the current joint states, replaces the joints named on the command line, '
    'publishes the full setpoint on /couch/setpoint and, with --wait, waits until every '
    'joint is within tolerance, printing the residuals. Positions in mm or degrees '
    '(--joint-mm, --joint-deg) or in SI (--joint, m or rad). Exit status 0 on success, 1 '
    'when the couch does not answer or settle in time, 2 for invalid input (nothing is '
    'published then). With --wait, a setpoint no joint answered within --resend-s is sent '
    'again with a fresh stamp.'
)
_EXAMPLE = ('couch_send_setpoint --model pps --joint-mm vertical=-12.5 --joint-deg rotation=2'
            ' --wait')

EXIT_OK = 0
EXIT_TIMEOUT = 1
EXIT_INVALID = 2


def parse_assignment(text: str, scale: float) -> tuple[str, float]:
    """Parse ``NAME=VALUE`` and return (name, VALUE * scale).

    Raises:
        SetpointError: for a missing ``=``, an empty name or a non-finite number.
    """
    name, sep, value = text.partition('=')
    if not sep or not name:
        msg = f'joint assignment {text!r}: expected NAME=VALUE'
        raise SetpointError(msg)
    try:
        number = float(value)
    except ValueError as err:
        msg = f'joint assignment {text!r}: {value!r} is not a number'
        raise SetpointError(msg) from err
    if not math.isfinite(number):
        msg = f'joint assignment {text!r}: {value!r} is not a finite number'
        raise SetpointError(msg)
    return name, number * scale


def requested_positions(
    model: names.CouchModel,
    si: Sequence[str],
    mm: Sequence[str],
    deg: Sequence[str],
) -> dict[str, float]:
    """Return the requested SI positions by joint name, checking names and units.

    Raises:
        SetpointError: unknown joint, a joint given twice, or mm for a revolute / degrees
            for a prismatic joint.
    """
    specs = {spec.name: spec for spec in names.joint_specs(model)}
    wanted: dict[str, float] = {}
    for texts, scale, unit in ((si, 1.0, None), (mm, 1e-3, 'm'), (deg, math.pi / 180, 'rad')):
        for text in texts:
            name, value = parse_assignment(text, scale)
            if name not in specs:
                msg = f'unknown joint {name!r} for the {model.value} couch; expected {list(specs)}'
                raise SetpointError(msg)
            if unit is not None and specs[name].kind.unit != unit:
                given = 'mm' if unit == 'm' else 'degrees'
                msg = f'joint {name!r} is {specs[name].kind.value}: {given} do not apply'
                raise SetpointError(msg)
            if name in wanted:
                msg = f'joint {name!r} is given twice'
                raise SetpointError(msg)
            wanted[name] = value
    if not wanted:
        msg = 'no joint given: use --joint, --joint-mm or --joint-deg'
        raise SetpointError(msg)
    return wanted


class Resender:
    """When to send an unanswered setpoint again (pure: given times and positions).

    The setpoint counts as answered once any joint has left its position at the first
    send by more than its tolerance; after that it is never sent again. Until then it is
    due every ``period_s`` (0 turns resending off). Once :meth:`halt` was called (a drive
    reported an e-stop, a stop or a fault) it is never due again, whatever comes after.
    """

    def __init__(self, start_position: np.ndarray, tolerance: np.ndarray, sent_s: float,
                 period_s: float) -> None:
        self.start_position = start_position.copy()
        self.tolerance = tolerance
        self.sent_s = sent_s
        self.period_s = period_s
        self.answered = False
        self.halted: str | None = None  # why it was halted, if it was
        self.resent = 0

    def halt(self, reason: str) -> None:
        """Never send again (latched: a reset of the drive does not undo it)."""
        if self.halted is None:
            self.halted = reason

    def due(self, now_s: float, position: np.ndarray) -> bool:
        """Whether to send again now; marks the setpoint answered once the couch moved."""
        if not self.answered and bool(
                np.any(np.abs(position - self.start_position) > self.tolerance)):
            self.answered = True
        return (not self.answered and self.halted is None and self.period_s > 0.0
                and now_s - self.sent_s >= self.period_s)

    def sent(self, now_s: float) -> None:
        """Record a send made again at ``now_s``."""
        self.sent_s = now_s
        self.resent += 1


class SetpointClient(CouchNode):
    """Publishes one setpoint and follows the joint states."""

    def __init__(self, model: names.CouchModel, key: bytes) -> None:
        super().__init__('couch_send_setpoint')
        self.joint_names = names.joint_names(model)
        self.latest: JointSample | None = None
        self.drive_halted: str | None = None  # the first drive state not running, latched
        self.publisher = self.create_publisher(JointState, names.TOPIC_SETPOINT, qos.COMMAND)
        # The drives follow this client's setpoints while it arms them (start_arming): 50
        # Hz, every arm lasting 0.1 s, from just before the setpoint until the client ends.
        self.arms = ArmStream(self, key, [self.publisher])
        self.arm_lost: str | None = None  # a drive's word that this client's arm ended
        self.create_subscription(JointState, names.TOPIC_JOINT_STATES, self._on_state,
                                 qos.STATE_LATEST)
        self.create_subscription(DiagnosticArray, names.TOPIC_DIAGNOSTICS,
                                 self._on_diagnostics, qos.STATE)

    def start_arming(self) -> None:
        """Arm the drives now and every 20 ms from here on (while the client spins)."""
        self.arms.arm(names.DRIVE_NODES)
        self.create_timer(0.02, lambda: self.arms.arm(names.DRIVE_NODES))

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for raw in msg.status:
            ended = next((kv.value for kv in raw.values if kv.key == 'arm_ended'), None)
            if self.arm_lost is None and ended == ended_text(self.arms.holder, 1):
                self.arm_lost = (f'{raw.name} lost this client\'s arm (none reached it within '
                                 '0.1 s: a busy machine?); run it again')
        if self.drive_halted is not None:
            return
        for raw in msg.status:
            try:
                status = status_from_msg(raw)
            except ContractError:
                continue  # someone else's malformed status says nothing of the drive
            state = status.values.get(names.DRIVE_STATE_KEY)
            if state is not None and state != names.DriveState.RUNNING.value:
                self.drive_halted = f'{status.name} reported drive state {state!r}'
                return

    def _on_state(self, msg: JointState) -> None:
        try:
            self.latest = joint_state_from_msg(
                msg, expected_names=self.joint_names, now_ns=None
            )
        except ContractError as err:
            self.get_logger().warning(f'ignoring joint state: {err}')

    def spin_until(self, condition: Callable[[], bool], timeout_s: float) -> bool:
        """Spin until ``condition()`` is true or ``timeout_s`` passes."""
        return spin_until(self, condition, timeout_s)


def _tolerances(joint_names: Sequence[str], model: names.CouchModel, tol_m: float, tol_rad: float) -> np.ndarray:
    kinds = {spec.name: spec.kind for spec in names.joint_specs(model)}
    return np.array(
        [tol_m if kinds[n] is names.JointKind.PRISMATIC else tol_rad for n in joint_names]
    )


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    parser = argparse.ArgumentParser(
        prog='couch_send_setpoint', description=textwrap.fill(_SUMMARY, 88),
        epilog=f'example:\n  {_EXAMPLE}', formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--model', default='hexapod', choices=[m.value for m in names.CouchModel])
    parser.add_argument('--joint', action='append', default=[], metavar='NAME=VALUE',
                        help='position in SI (m or rad)')
    parser.add_argument('--joint-mm', action='append', default=[], metavar='NAME=MM')
    parser.add_argument('--joint-deg', action='append', default=[], metavar='NAME=DEG')
    parser.add_argument('--wait', action='store_true', help='wait for the joints to settle')
    parser.add_argument('--timeout-s', type=float, default=10.0)
    parser.add_argument('--tolerance-mm', type=float, default=0.1)
    parser.add_argument('--tolerance-deg', type=float, default=0.01)
    parser.add_argument('--resend-s', type=float, default=1.0,
                        help='with --wait: send again when no joint moved for this long, s '
                             '(0: never)')
    add_operator_priority_argument(parser, 'its arms, which last 0.1 s, keep coming')
    parser.add_argument('--room-key-file', default='',
                        help='the room key that arms the drives (default: '
                             '$COUCH_ROOM_KEY_FILE, else ~/.config/couch/room_key)')
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the client; see the module docstring for the exit status."""
    args = build_parser().parse_args(argv)
    model = names.CouchModel.parse(args.model)
    try:
        wanted = requested_positions(model, args.joint, args.joint_mm, args.joint_deg)
        if not math.isfinite(args.resend_s) or args.resend_s < 0.0:
            msg = f'--resend-s {args.resend_s!r}: expected a finite number >= 0'
            raise SetpointError(msg)
    except SetpointError as err:
        print(f'couch_send_setpoint: {err}', file=sys.stderr)
        return EXIT_INVALID

    try:
        key = read_room_key(args.room_key_file)
    except ContractError as err:
        print(f'couch_send_setpoint: {err}', file=sys.stderr)
        return EXIT_INVALID
    init_ros()
    make_operator_realtime(args.thread_priority, 'couch_send_setpoint')
    node = SetpointClient(model, key)
    log_environment(node)
    try:
        if not node.spin_until(lambda: node.latest is not None, args.timeout_s):
            print(f'couch_send_setpoint: no {names.TOPIC_JOINT_STATES} within '
                  f'{args.timeout_s:g} s', file=sys.stderr)
            return EXIT_TIMEOUT
        if not node.spin_until(lambda: node.publisher.get_subscription_count() > 0, args.timeout_s):
            print(f'couch_send_setpoint: nobody subscribes to {names.TOPIC_SETPOINT}',
                  file=sys.stderr)
            return EXIT_TIMEOUT
        assert node.latest is not None
        start_position = node.latest.position.copy()
        target = start_position.copy()
        for i, name in enumerate(node.joint_names):
            target[i] = wanted.get(name, target[i])

        def send() -> None:
            setpoint = JointSample(names=node.joint_names, position=target,
                                   stamp_ns=node.get_clock().now().nanoseconds)
            node.publisher.publish(joint_state_to_msg(setpoint))

        # Armed first, so that the drive holds an arm when the setpoint comes (the two go on
        # different topics): the first arms, and a few 20 ms ticks.
        node.start_arming()
        arms_sent = node.arms.sent
        node.spin_until(lambda: node.arms.sent >= arms_sent + 3, 1.0)
        send()
        print(f'sent {names.TOPIC_SETPOINT}: ' + ', '.join(
            f'{n}={v:.6g}' for n, v in zip(node.joint_names, target)), flush=True)
        if not args.wait:
            # Armed until a joint answered: the drive takes the setpoint while armed.
            node.spin_until(lambda: node.latest is not None and bool(np.any(
                np.abs(node.latest.position - start_position) > 0.0)) or bool(
                np.all(start_position == target)), min(args.timeout_s, 2.0))
            return EXIT_OK
        tolerance = _tolerances(node.joint_names, model, args.tolerance_mm * 1e-3,
                                math.radians(args.tolerance_deg))
        started = time.monotonic()
        resender = Resender(start_position, tolerance, started, args.resend_s)

        def settled() -> bool:
            return node.latest is not None and bool(
                np.all(np.abs(node.latest.position - target) <= tolerance))

        def settled_or_due() -> bool:
            assert node.latest is not None
            if node.drive_halted is not None and resender.halted is None:
                resender.halt(node.drive_halted)
                print(f'{node.drive_halted}: the setpoint is not sent again', flush=True)
            return (settled() or node.arm_lost is not None
                    or resender.due(time.monotonic(), node.latest.position))

        ok = False
        while True:
            remaining_s = started + args.timeout_s - time.monotonic()
            if remaining_s <= 0.0 or not node.spin_until(settled_or_due, remaining_s):
                break
            if settled():
                ok = True
                break
            if node.arm_lost is not None:
                print(node.arm_lost, flush=True)
                break
            send()
            resender.sent(time.monotonic())
            print(f'no joint moved within {args.resend_s:g} s: sent again '
                  f'({resender.resent})', flush=True)
        residual = node.latest.position - target
        print(('settled' if ok else 'NOT settled') + f' after {time.monotonic() - started:.3f} s; '
              'residual: ' + ', '.join(f'{n}={r:.3g}' for n, r in zip(node.joint_names, residual)))
        return EXIT_OK if ok else EXIT_TIMEOUT
    except KeyboardInterrupt:
        return EXIT_TIMEOUT
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    raise SystemExit(main())
