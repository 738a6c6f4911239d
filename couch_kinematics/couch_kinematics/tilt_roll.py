"""Litzenberg et al. (1999): a tilt-and-roll table on a standard four-axis couch.

The floor turntable rotates everything above it by beta about the vertical axis through
the isocentre; the pedestal translates the table assembly; a universal joint (UJ) under
the table, off the isocentre, lets two linear actuators tilt the table by alpha about x'
and roll it by gamma about z''.

Paper axes → ``iec_fixed``: Litzenberg's x (left–right) is +X, his z (toward the gantry) is
+Y, his y (vertically down) is −Z. His rotation about the vertical y (beta) is therefore our
isocentric rotation about Z with the opposite sense; we use the IEC sense (counter-clockwise
seen from above is positive). Tilt about x' is pitch about X', roll about z'' is roll about
Y'', so eq. 1 is the intrinsic Z, X', Y'' decomposition R = Rz(beta)·Rx(alpha)·Ry(gamma).

The couch reference system (CRS) is centred on the UJ with axes that turn with the
turntable; mount positions are measured in it with the table level (a_nt top, a_nb bottom).
With U0 the UJ's position in ``iec_fixed`` at the zero position, the table-top pose for
joints (p, beta, dL) is

    table_top2room = Rz(beta) · Trans(p) · Trans(U0) · Rx(alpha)·Ry(gamma) · Trans(-U0)

so for a correction (R, t) the pedestal translation (eq. 2–4, the isocentre's displacement in
the CRS) is p = Rz(beta)^T t + (Rx(alpha)Ry(gamma) − I)·U0: the setup translation plus the
UJ's displacement due to rotations about the isocentre. The actuator change is eq. 5–6,
dL_n = |Rx(alpha)Ry(gamma)·a_nt − a_nb| − L_n with L_n = |a_nt − a_nb|. Forward kinematics
solves the two length equations for (alpha, gamma) by Newton's method.

Joints: ``pedestal_x pedestal_y pedestal_z`` (m, in the CRS axes), ``turntable`` (beta,
rad), ``actuator_1 actuator_2`` (length change from the level table, m).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from couch_kinematics.base import CouchKinematics, Limit
from couch_kinematics.errors import ConvergenceError, GeometryError, WorkspaceError
from couch_kinematics.geometry import array, limit_pair, load_geometry, motion_limits
from couch_kinematics.poses import check_pose, rot_x, rot_y, rot_z

JOINT_NAMES = ('pedestal_x', 'pedestal_y', 'pedestal_z', 'turntable', 'actuator_1', 'actuator_2')

#: Newton's method on the actuator lengths: stop below this step (rad), give up after this many.
FK_TOLERANCE_RAD = 1e-14
FK_MAX_ITERATIONS = 50


_EX_CROSS = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
_EY_CROSS = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])


class TiltRollTable(CouchKinematics):
    """The tilt-and-roll table of Litzenberg et al., with its geometry file.

    Args:
        geometry: a YAML file; None for the packaged ``tilt_roll.yaml``.
        overrides: values replacing those of the file (for calibration and tests), e.g.
            ``{'top_mounts_m': ...}``.
    """

    model = 'tilt_roll'
    joint_names = JOINT_NAMES
    joint_units = ('m', 'm', 'm', 'rad', 'm', 'm')

    def __init__(
        self, geometry: str | Path | None = None, overrides: dict[str, Any] | None = None
    ) -> None:
        data, origin = load_geometry(geometry, 'tilt_roll.yaml')
        data = {**data, **(overrides or {})}
        self.origin = origin
        self._remember(geometry, overrides)
        self.universal_joint_m = array(data, 'universal_joint_m', (3,), origin)
        self.top_mounts_m = array(data, 'top_mounts_m', (2, 3), origin)
        self.bottom_mounts_m = array(data, 'bottom_mounts_m', (2, 3), origin)
        self.lengths_m = np.linalg.norm(self.top_mounts_m - self.bottom_mounts_m, axis=1)
        if (self.lengths_m < 1e-3).any():
            msg = f'{origin}: actuator mounts coincide (lengths {self.lengths_m.tolist()} m)'
            raise GeometryError(msg)
        deg = math.pi / 180.0
        self.tilt_limit = Limit('tilt', *limit_pair(data, 'tilt_deg', origin, deg), 'rad')
        self.roll_limit = Limit('roll', *limit_pair(data, 'roll_deg', origin, deg), 'rad')
        actuator = limit_pair(data, 'actuator_m', origin)
        actuator_motion = motion_limits(data, 'actuator', origin)
        self.joint_limits = (
            Limit('pedestal_x', *limit_pair(data, 'pedestal_x_m', origin), 'm',
                  *motion_limits(data, 'pedestal_x', origin)),
            Limit('pedestal_y', *limit_pair(data, 'pedestal_y_m', origin), 'm',
                  *motion_limits(data, 'pedestal_y', origin)),
            Limit('pedestal_z', *limit_pair(data, 'pedestal_z_m', origin), 'm',
                  *motion_limits(data, 'pedestal_z', origin)),
            Limit('turntable', *limit_pair(data, 'turntable_deg', origin, deg), 'rad',
                  *motion_limits(data, 'turntable', origin)),
            Limit('actuator_1', *actuator, 'm', *actuator_motion),
            Limit('actuator_2', *actuator, 'm', *actuator_motion),
        )
        jac = self._length_jacobian(0.0, 0.0)
        if abs(np.linalg.det(jac)) < 1e-9:
            msg = f'{origin}: the actuators cannot set tilt and roll independently (singular)'
            raise GeometryError(msg)

    # ---------------------------------------------------------------- inverse

    def inverse(self, table_top2room: npt.ArrayLike) -> np.ndarray:
        """Joints for a table-top pose (eq. 1–6); refuses out-of-range angles and joints."""
        pose = check_pose(table_top2room)
        rotation, t = pose[:3, :3], pose[:3, 3]
        # Intrinsic Z, X', Y'': R = Rz(beta) Rx(alpha) Ry(gamma); R[2,1] = sin(alpha).
        alpha = math.asin(max(-1.0, min(1.0, rotation[2, 1])))
        beta = math.atan2(-rotation[0, 1], rotation[1, 1])
        gamma = math.atan2(-rotation[2, 0], rotation[2, 2])
        self.tilt_limit.check(alpha)
        self.roll_limit.check(gamma)
        self.joint_limits[3].check(beta)
        tilt_roll = rot_x(alpha) @ rot_y(gamma)
        pedestal = rot_z(beta).T @ t + tilt_roll @ self.universal_joint_m - self.universal_joint_m
        delta_l = self._lengths(tilt_roll) - self.lengths_m
        joints = np.array([*pedestal, beta, *delta_l])
        for limit, value in zip(self.joint_limits, joints.tolist()):
            limit.check(value)
        return joints

    def _lengths(self, tilt_roll: np.ndarray) -> np.ndarray:
        lengths: np.ndarray = np.linalg.norm(self.top_mounts_m @ tilt_roll.T - self.bottom_mounts_m, axis=1)
        return lengths

    # ---------------------------------------------------------------- forward

    def tilt_roll_from_lengths(self, delta_l_m: npt.ArrayLike) -> tuple[float, float]:
        """Solve the two actuator-length equations (eq. 6) for (alpha, gamma) in rad.

        Raises:
            ConvergenceError: Newton's method did not converge.
            WorkspaceError: the solution lies beyond 4 times the angle limits (another branch).
        """
        target_sq = (self.lengths_m + np.asarray(delta_l_m, dtype=np.float64)) ** 2
        alpha = gamma = 0.0
        for _ in range(FK_MAX_ITERATIONS):
            w = self.top_mounts_m @ (rot_x(alpha) @ rot_y(gamma)).T - self.bottom_mounts_m
            residual = np.einsum('ij,ij->i', w, w) - target_sq
            step = np.linalg.solve(self._length_jacobian(alpha, gamma), residual)
            alpha -= step[0]
            gamma -= step[1]
            if abs(step[0]) < FK_TOLERANCE_RAD and abs(step[1]) < FK_TOLERANCE_RAD:
                break
        else:
            msg = (
                f'tilt/roll from actuator changes {np.asarray(delta_l_m).tolist()} m did not '
                f'converge in {FK_MAX_ITERATIONS} iterations'
            )
            raise ConvergenceError(msg)
        bound = 4 * max(abs(self.tilt_limit.low), self.tilt_limit.high,
                        abs(self.roll_limit.low), self.roll_limit.high)
        if abs(alpha) > bound or abs(gamma) > bound:
            msg = f'actuator changes {np.asarray(delta_l_m).tolist()} m give no tilt/roll near level'
            raise WorkspaceError(msg)
        return alpha, gamma

    def _length_jacobian(self, alpha: float, gamma: float) -> np.ndarray:
        """d(|w_n|^2)/d(alpha, gamma), shape (2, 2), with w_n = Rx Ry a_nt - a_nb."""
        rx, ry = rot_x(alpha), rot_y(gamma)
        top = self.top_mounts_m @ (rx @ ry).T
        w = top - self.bottom_mounts_m
        d_alpha = top @ _EX_CROSS.T  # Ex x (Rx Ry a)
        d_gamma = self.top_mounts_m @ (rx @ _EY_CROSS @ ry).T
        return 2.0 * np.stack(
            [np.einsum('ij,ij->i', w, d_alpha), np.einsum('ij,ij->i', w, d_gamma)], axis=1
        )

    def forward(self, joints: npt.ArrayLike) -> np.ndarray:
        """Table-top pose for joints (pedestal, turntable, actuator changes)."""
        q = self.check_joints(joints, limits=False)
        alpha, gamma = self.tilt_roll_from_lengths(q[4:6])
        tilt_roll = rot_x(alpha) @ rot_y(gamma)
        turn = rot_z(q[3])
        pose = np.eye(4)
        pose[:3, :3] = turn @ tilt_roll
        pose[:3, 3] = turn @ (q[:3] + self.universal_joint_m - tilt_roll @ self.universal_joint_m)
        return pose

    def geometry(self) -> dict[str, Any]:
        """The parameters in use (SI)."""
        return {
            'source': self.origin,
            'universal_joint_m': self.universal_joint_m.tolist(),
            'top_mounts_m': self.top_mounts_m.tolist(),
            'bottom_mounts_m': self.bottom_mounts_m.tolist(),
            'actuator_lengths_m': self.lengths_m.tolist(),
            'limits': {
                **{lim.name: lim.as_dict() for lim in self.joint_limits},
                'tilt': self.tilt_limit.as_dict(),
                'roll': self.roll_limit.as_dict(),
            },
        }
