"""``couch_send_correction``: send one setup correction and report what became of it.

    couch_send_correction --translation-mm X Y Z --rotation-deg ROT PITCH ROLL
                          [--wait] [--hold-enable] [--thread-priority 35] [--timeout-s 30]
                          [--tolerance-mm 0.1] [--tolerance-deg 0.01]

Publishes the correction on ``/couch/correction_request`` (the motion to apply to the table
top, in iec_fixed: translation, then the rotations about the isocentre — ROT about the
vertical, PITCH about the lateral, ROLL about the longitudinal axis, composed as in
couch_kinematics' ``pose_from_correction``), waits for the controller's status and prints
it (accepted with the predicted move time, or rejected with the reason). With ``--wait`` it
also waits until the couch has settled and prints the final residual, checked against the
tolerances given here as well. ``--hold-enable`` keeps ``/couch/enable`` pressed while it
runs (a hold-to-run pendant), and releases it (a false) at the end, on every way out once a
true of its own may have started a hold. A refresh the controller refuses (the enable
lapsed: not refreshed within the controller's timeout, as when the link or this process
was held up; or held since before a stop) ends the run with the controller's reason: the
couch does not move on that hold again. A press refused because the enable lapsed before
this run held it is not retried, and that lapse is not released here: it is its holder's.
While it holds the enable the client runs under SCHED_FIFO at ``--thread-priority`` (35 by
default, where the system allows it; 0: the default policy), as a pendant's switch is not
delayed by a busy computer.

Exit status: 0 on success, 1 on rejection, abort, timeout or a refused refresh of the held
enable (with the reason), 2 for invalid arguments.
"""

from __future__ import annotations

import argparse
import math
import sys
import textwrap
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import TransformStamped
from std_srvs.srv import SetBool

from couch_controller.motion import ENABLE_LAPSED
from couch_interfaces import names, qos
from couch_interfaces.conversions import (
    StampedTransform,
    status_from_msg,
    transform_to_msg,
)
from couch_interfaces.errors import ContractError
from couch_interfaces.node_support import CouchNode, init_ros, log_environment, spin_until
from couch_interfaces.realtime import add_operator_priority_argument, make_operator_realtime
from couch_interfaces.statuses import ANSWERS, OUTCOMES, CorrectionResult, StatusKey, StatusName
from couch_kinematics.poses import pose_from_correction

#: What --help says it does, and its example command line.
_SUMMARY = (
    'Publishes one setup correction on /couch/correction_request (the motion to apply to '
    'the table top in iec_fixed: translation, then ROT about the vertical, PITCH about the '
    "lateral and ROLL about the longitudinal axis), prints the controller's answer "
    '(accepted with the predicted move time, or rejected with the reason) and, with --wait,'
    ' the settled residual. --hold-enable keeps /couch/enable pressed while it runs (a '
    'refresh the controller refuses ends the run). Exit status 0 on success, 1 on '
    'rejection, abort, timeout or a refused refresh, 2 for invalid arguments.'
)
_EXAMPLE = ('couch_send_correction --translation-mm 3 -2 4 --rotation-deg 1 0.5 -0.8 --wait'
            ' --hold-enable')

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_INVALID = 2
#: How often the enable is refreshed with --hold-enable, s (the controller's default
#: timeout is 0.5 s).
ENABLE_PERIOD_S = 0.15


class HeldEnable:
    """What the controller's answers to this run's trues say (no ROS: the answers are
    read from futures as they complete).

    ``held``: a true of this run's was taken, or refused with the hold going on, or its call
    ended without an answer (it may have been taken): a false is owed at the end, as a hold
    left to lapse would refuse the next operator's press. A true refused for a lapse is
    no hold of this run's, unless it held before (then the lapse is its own).
    ``refused``: why the controller refused the first refused refresh (None: none was).
    """

    def __init__(self) -> None:
        self.held = False
        self.refused: str | None = None
        self._unanswered: list[tuple[Any, bool]] = []  # (future, whether a refresh)

    def sent(self, future: Any, refresh: bool) -> None:
        self._unanswered.append((future, refresh))

    @property
    def waiting(self) -> bool:
        """A true is not answered yet."""
        return bool(self._unanswered)

    @property
    def owes_release(self) -> bool:
        """A hold of this run's may be on: send the false."""
        return self.held or self.waiting

    def collect(self) -> None:
        """Read the answers that have come."""
        for entry in [e for e in self._unanswered if e[0].done()]:
            self._unanswered.remove(entry)
            future, refresh = entry
            answer = future.result()
            if answer is None:  # the call ended without an answer: it may have been taken
                self.held = True
                continue
            if answer.success or not answer.message.startswith(ENABLE_LAPSED):
                self.held = True
            if refresh and not answer.success and self.refused is None:
                self.refused = answer.message


class CorrectionClient(CouchNode):
    def __init__(self) -> None:
        super().__init__('couch_send_correction')
        self.statuses: list = []
        self.publisher = self.create_publisher(TransformStamped, names.TOPIC_CORRECTION_REQUEST,
                                               qos.COMMAND)
        self.create_subscription(DiagnosticStatus, names.TOPIC_CORRECTION_STATUS, self._on_status,
                                 qos.LATCHED_STATUS)
        self.enable = self.create_client(SetBool, names.SERVICE_ENABLE)
        self.holding = False  # refreshing the enable
        self.answers = HeldEnable()
        self._last_enable = -math.inf

    def _on_status(self, msg: DiagnosticStatus) -> None:
        try:
            self.statuses.append(status_from_msg(msg))
        except ContractError:
            pass

    def press(self, on: bool):  # noqa: ANN201 - an rclpy Future or None
        if self.enable.service_is_ready():
            self._last_enable = time.monotonic()
            future = self.enable.call_async(SetBool.Request(data=on))
            if on:
                self.answers.sent(future, refresh=self.holding)
            return future
        return None

    @property
    def refused(self) -> str | None:
        """Why the controller refused a refresh of the held enable (None: it did not)."""
        return self.answers.refused

    def _refresh_enable(self) -> None:
        self.answers.collect()
        if (self.holding and self.refused is None
                and time.monotonic() - self._last_enable >= ENABLE_PERIOD_S):
            self.press(True)

    def spin_until(self, condition: Callable[[], bool], timeout_s: float) -> bool:
        """Spin (refreshing a held enable) until ``condition()``, a refused refresh or
        ``timeout_s``."""
        return spin_until(self, lambda: self.refused is not None or condition(), timeout_s,
                          0.02, self._refresh_enable)

    def release(self) -> None:
        """Stop refreshing, read the answers still due (0.5 s at most) and, if a true of
        this run's may have started a hold, send the false and wait for it (1 s at most)."""
        self.holding = False
        answers = self.answers
        spin_until(self, lambda: not answers.waiting, 0.5, 0.02, answers.collect)
        answers.collect()
        if answers.owes_release:
            future = self.press(False)
            if future is not None:
                spin_until(self, future.done, 1.0, 0.02)

    def status_for(self, stamp_ns: int, results: Sequence[str]):  # noqa: ANN201
        for status in self.statuses:
            if (status.name == StatusName.CORRECTION
                    and status.values.get(StatusKey.REQUEST_STAMP_NS) == str(stamp_ns)
                    and status.values.get(StatusKey.RESULT) in results):
                return status
        return None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='couch_send_correction', description=textwrap.fill(_SUMMARY, 88),
        epilog=f'example:\n  {_EXAMPLE}', formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--translation-mm', type=float, nargs=3, required=True,
                        metavar=('X', 'Y', 'Z'))
    parser.add_argument('--rotation-deg', type=float, nargs=3, default=[0.0, 0.0, 0.0],
                        metavar=('ROT', 'PITCH', 'ROLL'))
    parser.add_argument('--wait', action='store_true', help='wait until the couch has settled')
    parser.add_argument('--hold-enable', action='store_true',
                        help='hold /couch/enable while running')
    add_operator_priority_argument(parser, 'with --hold-enable, its refreshes keep coming within '
                                   'the 0.5 s')
    parser.add_argument('--timeout-s', type=float, default=30.0)
    parser.add_argument('--tolerance-mm', type=float, default=0.1)
    parser.add_argument('--tolerance-deg', type=float, default=0.01)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    values = [*args.translation_mm, *args.rotation_deg]
    if not all(math.isfinite(v) for v in values):
        print(f'couch_send_correction: non-finite value in {values}', file=sys.stderr)
        return EXIT_INVALID
    rot, pitch, roll = (math.radians(v) for v in args.rotation_deg)
    correction = pose_from_correction(np.asarray(args.translation_mm) * 1e-3, [rot, pitch, roll])
    init_ros()
    if args.hold_enable:  # a hold-to-run switch no busy machine may delay (OPERATOR_PRIORITY)
        make_operator_realtime(args.thread_priority, 'couch_send_correction')
    node = CorrectionClient()
    log_environment(node)
    code = EXIT_FAILED
    try:
        code = _correct(node, args, correction)
    except KeyboardInterrupt:
        pass
    finally:
        try:
            node.release()
        finally:
            node.destroy_node()
            rclpy.try_shutdown()
    if node.refused is not None:
        print(f'couch_send_correction: the controller refused a refresh of the held enable: '
              f'{node.refused}', file=sys.stderr)
        code = EXIT_FAILED
    return code


def _correct(node: CorrectionClient, args: argparse.Namespace, correction: np.ndarray) -> int:
    """Send the correction and follow it; the exit status (the caller releases the enable)."""
    if not node.spin_until(lambda: node.publisher.get_subscription_count() > 0,
                           min(args.timeout_s, 10.0)):
        print(f'couch_send_correction: nobody subscribes to '
              f'{names.TOPIC_CORRECTION_REQUEST} (is couch_controller running?)',
              file=sys.stderr)
        return EXIT_FAILED
    if args.hold_enable:
        if not node.spin_until(node.enable.service_is_ready, 10.0):
            print(f'couch_send_correction: no {names.SERVICE_ENABLE} service', file=sys.stderr)
            return EXIT_FAILED
        # Press until the controller accepts (it refuses while it has no couch state); a
        # lapse before this run held the enable is not retried: it stands until a false.
        deadline = time.monotonic() + 10.0
        while True:
            future = node.press(True)
            if future is not None:
                node.spin_until(future.done, 2.0)
            answer = future.result() if future is not None and future.done() else None
            if answer is not None and answer.success:
                break
            lapsed = answer is not None and answer.message.startswith(ENABLE_LAPSED)
            if lapsed or time.monotonic() > deadline:
                reason = answer.message if answer is not None else 'no answer'
                node.answers.collect()
                if lapsed and not node.answers.held:
                    reason += ' (a hold from before this run: a false on /couch/enable ends it)'
                print(f'couch_send_correction: motion not enabled: {reason}', file=sys.stderr)
                return EXIT_FAILED
            node.spin_until(lambda: False, 0.2)
        node.holding = True
    stamp_ns = node.get_clock().now().nanoseconds
    node.publisher.publish(transform_to_msg(StampedTransform.from_matrix(correction, stamp_ns)))
    found = node.spin_until(lambda: node.status_for(stamp_ns, ANSWERS) is not None, 5.0)
    if node.refused is not None:
        return EXIT_FAILED  # main says why
    if not found:
        print('couch_send_correction: no answer from the controller within 5 s', file=sys.stderr)
        return EXIT_FAILED
    answer = node.status_for(stamp_ns, ANSWERS)
    print(answer.message)
    if answer.values[StatusKey.RESULT] == CorrectionResult.REJECTED:
        return EXIT_FAILED
    if not args.wait:
        return EXIT_OK
    found = node.spin_until(lambda: node.status_for(stamp_ns, OUTCOMES) is not None,
                            args.timeout_s)
    if node.refused is not None:
        return EXIT_FAILED
    if not found:
        print(f'couch_send_correction: not settled within {args.timeout_s:g} s', file=sys.stderr)
        return EXIT_FAILED
    final = node.status_for(stamp_ns, OUTCOMES)
    print(final.message)
    if final.values[StatusKey.RESULT] != CorrectionResult.SETTLED:
        return EXIT_FAILED
    residual_mm = float(final.values['residual_mm'])
    residual_deg = float(final.values['residual_deg'])
    ok = residual_mm <= args.tolerance_mm and residual_deg <= args.tolerance_deg
    print(f'residual {residual_mm:.4f} mm, {residual_deg:.5f} deg: '
          + ('within' if ok else 'OUTSIDE') + f' {args.tolerance_mm:g} mm, '
          f'{args.tolerance_deg:g} deg')
    return EXIT_OK if ok else EXIT_FAILED

if __name__ == '__main__':
    raise SystemExit(main())
