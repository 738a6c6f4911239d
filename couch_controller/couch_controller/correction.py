"""Setup correction: from a 6-DOF correction request to a planned, checked joint move.

A correction request is the rigid motion, in ``iec_fixed``, that brings the patient from
where imaging found them to where the plan wants them: applied to the table top's current
pose (``target = correction · current``, the rotation about the isocentre). The planner
checks it (finite, rigid, within the configured magnitude, reachable within the couch
model's joint limits, a path clear of the keep-out zones), and returns the time-optimal
joint move that the controller streams as setpoints.

Pure code, no ROS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from couch_controller.errors import CorrectionRejected as CorrectionRejected  # where it was
from couch_controller.motion import JointMove, ZoneGuard
from couch_kinematics.base import CouchKinematics
from couch_kinematics.errors import KinematicsError
from couch_kinematics.poses import check_pose, pose_residual

#: How the couch's own position loops follow a planned move, as a first-order lag time
#: constant (``JointMove.response_s``), s, per couch model; a model not named follows its
#: trajectory closely (the PPS and the tilt-and-roll table, with velocity and acceleration
#: feedforward, settle within 10 % of it). The Protura-type hexapod's drives have no velocity
#: feedforward (Jöhl et al.'s feedforward is static) and lag: 0.27 s puts the README's
#: correction and ten random ones within 5 mm / 2° at 0.90-1.11 of the settle time measured
#: on the simulated couch (couch_sim's plant; doc/controller.md).
MOVE_RESPONSE_TIME_CONSTANT_S: dict[str, float] = {'hexapod': 0.27}


@dataclass(frozen=True)
class CorrectionPlan:
    """What an accepted correction will do."""

    correction: np.ndarray  # (4, 4) as requested
    start_pose: np.ndarray  # (4, 4) table top when planned
    target_pose: np.ndarray  # (4, 4)
    move: JointMove
    in_buffer: bool  # the path passes a keep-out buffer: speed limited
    #: When the couch will be there (within the settle tolerance), s after the move's start:
    #: the trajectory and the couch's response to it (``JointMove.response_s``).
    response_s: float | None = None

    @property
    def predicted_s(self) -> float:
        """The predicted move time, s: the couch's response if known, else the trajectory's."""
        return self.move.duration_s if self.response_s is None else self.response_s

    def describe(self, joint_names: tuple[str, ...], units: tuple[str, ...]) -> dict[str, str]:
        """Key/values for the status message: target joints, predicted time."""
        values = {'predicted_move_time_s': f'{self.predicted_s:.3f}',
                  'speed_limited_by_buffer': str(self.in_buffer).lower()}
        for name, unit, q in zip(joint_names, units, self.move.goal):
            values[f'setpoint.{name}_{unit}'] = f'{q:.6f}'
        return values


class CorrectionPlanner:
    """Plans corrections for one couch model within its limits and the keep-out zones."""

    def __init__(self, kinematics: CouchKinematics, speed_limit: np.ndarray,
                 accel_limit: np.ndarray, guard: ZoneGuard | None = None,
                 max_translation_m: float = 0.1, max_rotation_rad: float = math.radians(10.0),
                 response_time_constant_s: float = 0.0, tolerance_m: float = 1e-4,
                 tolerance_rad: float = math.radians(0.01)):
        """``response_time_constant_s``: the couch's lag behind its trajectory
        (``MOVE_RESPONSE_TIME_CONSTANT_S``), and the settle tolerances the predicted move
        time is for."""
        self.kinematics = kinematics
        self.response_time_constant_s = response_time_constant_s
        self.tolerance_m = tolerance_m
        self.tolerance_rad = tolerance_rad
        self.speed_limit = np.broadcast_to(np.asarray(speed_limit, dtype=float), (6,)).copy()
        self.accel_limit = np.broadcast_to(np.asarray(accel_limit, dtype=float), (6,)).copy()
        self.guard = guard or ZoneGuard()
        self.max_translation_m = max_translation_m
        self.max_rotation_rad = max_rotation_rad

    def plan(self, correction: np.ndarray, current_pose: np.ndarray, current_joints: np.ndarray,
             now_s: float) -> CorrectionPlan:
        """Check and plan; raises CorrectionRejected with the specific reason."""
        try:
            correction = check_pose(correction)
        except KinematicsError as err:
            raise CorrectionRejected(f'malformed correction: {err}') from err
        shift_m = float(np.linalg.norm(correction[:3, 3]))
        if shift_m > self.max_translation_m:
            raise CorrectionRejected(f'correction translation {1e3 * shift_m:.1f} mm exceeds the '
                                     f'configured maximum {1e3 * self.max_translation_m:.1f} mm')
        _, angle = pose_residual(np.eye(4), correction)
        if angle > self.max_rotation_rad:
            raise CorrectionRejected(f'correction rotation {math.degrees(angle):.2f}° exceeds the '
                                     f'configured maximum {math.degrees(self.max_rotation_rad):.2f}°')
        target = correction @ current_pose
        try:
            goal = self.kinematics.inverse(target)
        except KinematicsError as err:
            raise CorrectionRejected(f'out of reach for the {self.kinematics.model} couch: {err}') \
                from err
        start = np.asarray(current_joints, dtype=float).reshape(6)
        move = JointMove(start, goal, self.speed_limit, self.accel_limit, now_s)
        violation, in_buffer = self.guard.check_path(
            lambda n: np.stack([self.kinematics.forward(q) for q in move.path(n)]),
            self.guard.travel_m(current_pose, target) + 1e-3)
        if violation is not None:
            raise CorrectionRejected(str(violation))
        if in_buffer:
            move = JointMove(start, goal, self.speed_limit, self.accel_limit, now_s,
                             speed_scale=self.guard.buffer_speed_scale)
        # The tolerance as a share of the motion: the residual shrinks with the joints' lag
        # (to first order in the small motion of a correction).
        travel_m, travel_rad = pose_residual(target, current_pose)
        fraction = min(1.0, self.tolerance_m / max(travel_m, 1e-12),
                       self.tolerance_rad / max(travel_rad, 1e-12))
        response = move.response_s(self.response_time_constant_s, fraction)
        return CorrectionPlan(correction, np.array(current_pose), target, move, in_buffer,
                              response)
