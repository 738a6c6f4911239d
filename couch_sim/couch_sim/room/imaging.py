"""``couch_imaging``: a simulated image-guidance system that finds and verifies the setup error.

As in the papers' workflow (Litzenberg et al.: marker positions from orthogonal radiographs
compared with the planned reference), the patient lies on the table top displaced from the
plan by a setup error E (``setup_error_mm`` / ``setup_error_deg``, or drawn at random within
``random_error_mm`` / ``random_error_deg`` with ``seed``). The patient's pose in the room is
T · E, T the measured table-top pose. "Imaging" measures it with a given uncertainty
(±``noise_mm`` 0.1 mm and ±``noise_deg`` 0.5° per axis as two standard deviations of a
normal distribution, seeded) and asks
for the correction C = (T · E · noise)⁻¹ on ``/couch/correction_request``. Once the
controller reports the correction settled (``/couch/correction_status``) and the couch has
rested ``settle_s``, it images again (verification) and publishes the residual on
``/diagnostics`` (``couch_imaging``: ``residual_mm``, ``residual_deg``, ``attempt``, the
true residual too, which only a simulation knows). It corrects again while the measured
residual exceeds ``tolerance_mm`` / ``tolerance_deg``, up to ``max_attempts``, as clinics do.
It images only while the controller reports motion enabled and idle (its statuses on
``/couch/correction_status``). The controller executes one correction per press of the
enable: a request it refuses for the couch's state (``retry: true``: not enabled, busy, one
correction per press) is asked again, with a new image, once the operator has pressed the
enable anew. Its states: waiting, correcting, verifying, verified, failed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, TransformStamped

from couch_interfaces import names, qos
from couch_interfaces.conversions import (
    Level,
    StampedTransform,
    Status,
    pose_from_msg,
    status_from_msg,
    status_to_msg,
    transform_to_msg,
)
from couch_interfaces.errors import ContractError
from couch_interfaces.node_support import CouchNode, declare_parameters, run_node
from couch_interfaces.params import NodeHelp, ParameterSpec
from couch_interfaces.statuses import CorrectionResult, ImagingState, MotionState, StatusKey, StatusName
from couch_kinematics.poses import pose_from_correction, pose_residual


def perturbation(translation_m: npt.ArrayLike, angles_rad: npt.ArrayLike) -> np.ndarray:
    """A rigid displacement: translation, then rotations about z, x, y (as corrections)."""
    return pose_from_correction(np.asarray(translation_m, float), np.asarray(angles_rad, float))


PARAMETERS = (
    ParameterSpec('setup_error_mm', (0.0, 0.0, 0.0), 'setup error translation x y z (all zero '
                  'with setup_error_deg and random_error_mm > 0: drawn at random)', unit='mm',
                  min_items=3, max_items=3),
    ParameterSpec('setup_error_deg', (0.0, 0.0, 0.0), 'setup error rotation (vertical axis), '
                  'pitch, roll', unit='deg', min_items=3, max_items=3),
    ParameterSpec('random_error_mm', 5.0, 'bound of a random setup error per axis (0: off)',
                  unit='mm', minimum=0.0),
    ParameterSpec('random_error_deg', 2.0, 'bound of a random setup error per axis',
                  unit='deg', minimum=0.0),
    ParameterSpec('seed', 7, 'random seed of the setup error and of the imaging noise',
                  minimum=0),
    ParameterSpec('noise_mm', 0.1, 'imaging uncertainty, ± (2 sd per axis)', unit='mm',
                  minimum=0.0),
    ParameterSpec('noise_deg', 0.5, 'imaging uncertainty, ± (2 sd per axis)', unit='deg',
                  minimum=0.0),
    ParameterSpec('tolerance_mm', 0.5, 'accept the setup when the measured residual is within',
                  unit='mm', exclusive_minimum=0.0),
    ParameterSpec('tolerance_deg', 1.0, 'and within', unit='deg', exclusive_minimum=0.0),
    ParameterSpec('max_attempts', 3, 'corrections at most', minimum=1),
    ParameterSpec('settle_s', 0.5, 'rest after a settled correction before verifying',
                  unit='s', minimum=0.0),
    ParameterSpec('start_delay_s', 1.0, 'wait this long with couch state before the first '
                  'image', unit='s', minimum=0.0),
    ParameterSpec('min_subscribers', 1, 'first image once the request topic has this many '
                  'subscribers (the controller; a recorder is another)', minimum=0),
)

HELP = NodeHelp(
    'couch_imaging',
    'A simulated image-guidance system: the patient lies on the table top displaced from the '
    'plan by a setup error (given, or drawn at random with seed); "imaging" measures it with '
    'a given uncertainty and asks for the correction on /couch/correction_request. Once '
    'the controller reports it settled, it images again (verification), publishes the '
    'residual on /diagnostics and corrects again while outside tolerance, up to '
    'max_attempts. It images only while the controller reports motion enabled and idle.',
    PARAMETERS,
    'couch_imaging --ros-args -p setup_error_mm:="[2.0, -1.0, 0.5]" -p random_error_mm:=0.0',
)


class ImagingNode(CouchNode):
    def __init__(self) -> None:
        super().__init__('couch_imaging')
        p = declare_parameters(self, PARAMETERS)
        self.rng = np.random.default_rng(int(p['seed']))
        error_mm = np.asarray(p['setup_error_mm'], float)
        error_deg = np.asarray(p['setup_error_deg'], float)
        if not np.any(error_mm) and not np.any(error_deg) and p['random_error_mm'] > 0:
            error_mm = self.rng.uniform(-1, 1, 3) * float(p['random_error_mm'])
            error_deg = self.rng.uniform(-1, 1, 3) * float(p['random_error_deg'])
        self.error = perturbation(error_mm * 1e-3, np.radians(error_deg))
        self.error_mm, self.error_deg = error_mm, error_deg
        self.p = p
        self.pose: np.ndarray | None = None
        self.first_pose_s: float | None = None
        self.state = ImagingState.WAITING
        self.motion_state: str = MotionState.DISABLED
        # A request refused for the couch's state (not enabled, busy, one correction per
        # press) is asked again once motion is enabled anew: after a new press.
        self.await_press = False
        self.attempt = 0
        self.request_stamp: int | None = None
        self.settled_at: float | None = None
        self.last: dict[str, float] = {}
        self.request_pub = self.create_publisher(TransformStamped, names.TOPIC_CORRECTION_REQUEST,
                                                 qos.COMMAND)
        self.diag_pub = self.create_publisher(DiagnosticArray, names.TOPIC_DIAGNOSTICS, qos.STATE)
        self.create_subscription(PoseStamped, names.TOPIC_TABLE_TOP_POSE, self.on_pose,
                                 qos.STATE_LATEST)
        self.create_subscription(DiagnosticStatus, names.TOPIC_CORRECTION_STATUS, self.on_status,
                                 qos.LATCHED_STATUS)
        self.create_timer(0.05, self.on_tick)
        self.create_timer(1.0, self.report)
        self.get_logger().info(
            'setup error ' + ', '.join(f'{v:.2f}' for v in error_mm) + ' mm, '
            + ', '.join(f'{v:.2f}' for v in error_deg) + ' deg')

    def now_s(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def on_pose(self, msg: PoseStamped) -> None:
        try:
            self.pose = pose_from_msg(msg, now_ns=None).matrix
        except ContractError:
            return
        if self.first_pose_s is None:
            self.first_pose_s = self.now_s()

    def on_status(self, msg: DiagnosticStatus) -> None:
        try:
            status = status_from_msg(msg)
        except ContractError:
            return
        values = status.values
        if status.name == StatusName.MOTION and StatusKey.TO in values:
            self.motion_state = values[StatusKey.TO]
            if self.motion_state == MotionState.IDLE and values.get(StatusKey.FROM) in (
                    MotionState.DISABLED, MotionState.STOPPED):
                self.await_press = False
            return
        if self.request_stamp is None or values.get(StatusKey.REQUEST_STAMP_NS) != str(self.request_stamp):
            return
        result = values.get(StatusKey.RESULT)
        if result == CorrectionResult.REJECTED and values.get(StatusKey.RETRY) == 'true' and \
                self.state == ImagingState.CORRECTING:
            # Not the correction's fault: wait until motion is enabled anew, and ask again.
            self.attempt -= 1
            self.state = ImagingState.WAITING
            self.await_press = True
            return
        if result == CorrectionResult.SETTLED and self.state == ImagingState.CORRECTING:
            self.state, self.settled_at = ImagingState.VERIFYING, self.now_s()
        elif result in (CorrectionResult.REJECTED, CorrectionResult.ABORTED,
                        CorrectionResult.NOT_SETTLED) and self.state == ImagingState.CORRECTING:
            self.get_logger().warning(f'correction {result}: {status.message}; imaging again')
            self.state, self.settled_at = ImagingState.VERIFYING, self.now_s()

    def image(self) -> tuple[np.ndarray, np.ndarray]:
        """(measured patient pose, true patient pose) in the room."""
        assert self.pose is not None
        true = self.pose @ self.error
        noise = perturbation(self.rng.normal(0.0, 0.5 * self.p['noise_mm'] * 1e-3, 3),
                             np.radians(self.rng.normal(0.0, 0.5 * self.p['noise_deg'], 3)))
        return true @ noise, true

    def request(self, measured: np.ndarray) -> None:
        correction = np.linalg.inv(measured)
        self.request_stamp = self.get_clock().now().nanoseconds
        self.request_pub.publish(transform_to_msg(StampedTransform.from_matrix(correction,
                                                                               self.request_stamp)))
        self.attempt += 1
        self.state = ImagingState.CORRECTING
        self.get_logger().info(f'correction {self.attempt} requested')

    def on_tick(self) -> None:
        now = self.now_s()
        if self.state == ImagingState.WAITING:
            if (self.first_pose_s is not None and now - self.first_pose_s >= self.p['start_delay_s']
                    and self.request_pub.get_subscription_count() >= self.p['min_subscribers']
                    and self.motion_state == MotionState.IDLE and not self.await_press):
                measured, true = self.image()
                self.record(measured, true)
                self.request(measured)
        elif self.state == ImagingState.VERIFYING and self.settled_at is not None \
                and now - self.settled_at >= self.p['settle_s']:
            measured, true = self.image()
            self.record(measured, true)
            within = (self.last['residual_mm'] <= self.p['tolerance_mm']
                      and self.last['residual_deg'] <= self.p['tolerance_deg'])
            if within:
                self.state = ImagingState.VERIFIED
            elif self.attempt >= self.p['max_attempts']:
                self.state = ImagingState.FAILED
            else:
                self.request(measured)
                return
            self.get_logger().info(f'setup {self.state}: residual {self.last["residual_mm"]:.3f} mm, '
                                   f'{self.last["residual_deg"]:.3f} deg after {self.attempt} '
                                   f'correction(s) (true {self.last["true_residual_mm"]:.3f} mm, '
                                   f'{self.last["true_residual_deg"]:.3f} deg)')
            self.report()

    def record(self, measured: np.ndarray, true: np.ndarray) -> None:
        m_t, m_r = pose_residual(np.eye(4), measured)
        t_t, t_r = pose_residual(np.eye(4), true)
        self.last = {'residual_mm': m_t * 1e3, 'residual_deg': math.degrees(m_r),
                     'true_residual_mm': t_t * 1e3, 'true_residual_deg': math.degrees(t_r)}

    def report(self) -> None:
        values = {'state': self.state.value, 'attempt': str(self.attempt),
                  'setup_error_mm': ' '.join(f'{v:.3f}' for v in self.error_mm),
                  'setup_error_deg': ' '.join(f'{v:.3f}' for v in self.error_deg),
                  **{k: f'{v:.4f}' for k, v in self.last.items()}}
        level = Level.ERROR if self.state is ImagingState.FAILED else Level.OK
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status_to_msg(Status(level, StatusName.IMAGING, f'setup {self.state}',
                                             'imaging', values))]
        self.diag_pub.publish(array)


def main(args: Sequence[str] | None = None) -> int:
    return run_node(ImagingNode, args, HELP)


if __name__ == '__main__':
    raise SystemExit(main())
