"""A Protura-type hexapod (Jöhl et al. 2016): six fixed-length legs on sliding base joints.

Leg i joins the platform at J_i (a point fixed to the table top) to its base joint
B_i = B_i0 + u_i·d_i, which slides along the fixed unit direction d_i; its length l_i is
constant. For a table-top pose (R, t) in ``iec_fixed``, J_i = R·J_i0 + t (J_i0 at the zero
pose) and u_i solves ||J_i - B_i0 - u_i·d_i|| = l_i, a quadratic with the roots

    u_i = w_i·d_i ∓ sqrt((w_i·d_i)^2 - ||w_i||^2 + l_i^2),   w_i = J_i - B_i0.

The home branch is the root that is 0 at the zero pose; with the leg vector v_i = J_i - B_i
it is the one where sign(v_i·d_i) stays that of home. A negative discriminant means the pose
is out of reach; a small |v_i·d_i| (the leg nearly perpendicular to its slide) is a
singularity, refused below ``min_leg_slide_cosine``.

The Jacobian du/dx with x = (t, ω) (ω the small rotation in ``iec_fixed``) has rows
[v_i, r_i × v_i] / (v_i·d_i), r_i = J_i - t. Forward kinematics inverts u(x) by Newton's
method from a seed pose.

Paper axes → ``iec_fixed``: Jöhl's x (longitudinal) is +Y, his y (lateral) is −X, his z
(vertical) is +Z. The paper gives no dimensions; the packaged ``hexapod.yaml`` is a
Protura-like layout designed (``couch_kinematics.hexapod_design``) to reproduce Table 1's
ratios of base-leg to platform speed.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from couch_kinematics.base import LIMIT_ROUNDING, CouchKinematics, Limit
from couch_kinematics.errors import (
    ConvergenceError,
    GeometryError,
    JointLimitError,
    KinematicsError,
    WorkspaceError,
)
from couch_kinematics.geometry import array, limit_pair, load_geometry, motion_limits
from couch_kinematics.poses import check_pose, check_poses, rigid_entries

JOINT_NAMES = tuple(f'base_leg_{i}' for i in range(1, 7))

#: Newton's method of the forward kinematics: stop when max |u(x) - u| is below this (m),
#: once the correction from that residual is applied too.
FK_TOLERANCE_M = 1e-12
FK_MAX_ITERATIONS = 30


def _rotation_from_vector(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues' formula), shape (3, 3)."""
    identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    return np.array(_rotate([float(v) for v in rotvec], identity))


def _rotate(rotvec: list[float], rotation: list[list[float]]) -> list[list[float]]:
    """exp([w]x)·R on Python floats, for the rotation vector w (rad).

    Hand-written Rodrigues' formula rather than scipy's ``Rotation.from_rotvec``: the
    Newton loop of the forward kinematics applies it every iteration, and building a scipy
    object costs more than the whole 3x3 product on floats. The product is written out
    (a ``sum`` over a generator took four times as long), in the order of the plant's
    compiled ``_rotate``, which gives the same bits.
    """
    x, y, z = rotvec
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-300:
        return rotation
    s, c1 = math.sin(angle) / angle, (1.0 - math.cos(angle)) / (angle * angle)
    a2 = angle * angle
    # exp([w]x) = I + s·[w]x + c1·[w]x², with [w]x² = w wᵀ - |w|² I
    m00, m01, m02 = 1.0 + c1 * (x * x - a2), -s * z + c1 * x * y, s * y + c1 * x * z
    m10, m11, m12 = s * z + c1 * x * y, 1.0 + c1 * (y * y - a2), -s * x + c1 * y * z
    m20, m21, m22 = -s * y + c1 * x * z, s * x + c1 * y * z, 1.0 + c1 * (z * z - a2)
    (a, b, c), (d, e, f), (g, h, i) = rotation
    return [
        [m00 * a + m01 * d + m02 * g, m00 * b + m01 * e + m02 * h, m00 * c + m01 * f + m02 * i],
        [m10 * a + m11 * d + m12 * g, m10 * b + m11 * e + m12 * h, m10 * c + m11 * f + m12 * i],
        [m20 * a + m21 * d + m22 * g, m20 * b + m21 * e + m22 * h, m20 * c + m21 * f + m22 * i],
    ]


class Hexapod(CouchKinematics):
    """Inverse (closed form) and forward (Newton) kinematics of the sliding-base hexapod.

    Args:
        geometry: a YAML file; None for the packaged ``hexapod.yaml``.
        overrides: values replacing those of the file.
    """

    model = 'hexapod'
    joint_names = JOINT_NAMES
    joint_units = ('m',) * 6

    def __init__(
        self, geometry: str | Path | None = None, overrides: dict[str, Any] | None = None
    ) -> None:
        data, origin = load_geometry(geometry, 'hexapod.yaml')
        data = {**data, **(overrides or {})}
        self.origin = origin
        self._remember(geometry, overrides)
        self.platform_joints_m = array(data, 'platform_joints_m', (6, 3), origin)
        self.base_joints_m = array(data, 'base_joints_m', (6, 3), origin)
        directions = array(data, 'slide_directions', (6, 3), origin)
        norms = np.linalg.norm(directions, axis=1)
        if (np.abs(norms - 1.0) > 1e-9).any():
            msg = f'{origin}: slide_directions must be unit vectors, norms {norms.tolist()}'
            raise GeometryError(msg)
        self.slide_directions = directions
        legs = self.platform_joints_m - self.base_joints_m
        self.leg_lengths_m = np.linalg.norm(legs, axis=1)
        self.leg_lengths_sq_m2 = self.leg_lengths_m**2
        home_cosine = np.einsum('ij,ij->i', legs, directions) / self.leg_lengths_m
        self.min_leg_slide_cosine = float(data.get('min_leg_slide_cosine', 0.1))
        if (np.abs(home_cosine) < self.min_leg_slide_cosine).any():
            msg = (
                f'{origin}: a leg is closer to perpendicular to its slide at home than '
                f'min_leg_slide_cosine = {self.min_leg_slide_cosine:g} (cosines {home_cosine.tolist()})'
            )
            raise GeometryError(msg)
        #: The home branch of each leg: u = w·d - sigma·sqrt(disc), sigma = sign(v·d) at home.
        self.branch_signs = np.sign(home_cosine)
        self._min_disc = ((self.min_leg_slide_cosine * self.leg_lengths_m) ** 2).tolist()
        low, high = limit_pair(data, 'base_leg_m', origin)
        motion = motion_limits(data, 'base_leg', origin)
        self.joint_limits = tuple(Limit(name, low, high, 'm', *motion) for name in JOINT_NAMES)
        self._low, self._high = low - LIMIT_ROUNDING, high + LIMIT_ROUNDING
        # Per-leg constants as floats for the single-pose path, transposed arrays for batches.
        self._legs = [
            (*j, *b, *dd, l2, sg)
            for j, b, dd, l2, sg in zip(
                self.platform_joints_m.tolist(), self.base_joints_m.tolist(),
                directions.tolist(), self.leg_lengths_sq_m2.tolist(), self.branch_signs.tolist())
        ]
        j0, b0 = self.platform_joints_m, self.base_joints_m
        self._j0_t = np.ascontiguousarray(j0.T)
        self._b0_t = np.ascontiguousarray(b0.T)
        self._d_t = np.ascontiguousarray(directions.T)
        self._dj = np.einsum('ia,ib->abi', directions, j0).reshape(9, 6)
        self._bj = np.einsum('ia,ib->abi', b0, j0).reshape(9, 6)
        self._bd = np.einsum('ij,ij->i', b0, directions)
        self._jj = np.einsum('ij,ij->i', j0, j0)
        self._bb = np.einsum('ij,ij->i', b0, b0)
        self._home_jacobian_inverse = np.linalg.inv(self._jacobian(rigid_entries(np.eye(4)), [0.0] * 6))

    # ---------------------------------------------------------------- inverse
    #
    # Single poses are computed on Python floats: with six legs, numpy's per-call cost on
    # (6, 3) arrays is several times the arithmetic (about 11 µs against 55 µs per IK here).
    # Batches use numpy (``inverse_batch``).

    def _solve(self, e: tuple[float, ...]) -> tuple[list[float], list[float]]:
        """(u, disc) for the pose entries ``e`` (see ``poses.rigid_entries``), no checks."""
        a, b, c, tx, d, f, g, ty, h, i, k, tz = e
        u, discs = [], []
        for jx, jy, jz, bx, by, bz, dx, dy, dz, l2, sigma in self._legs:
            wx = a * jx + b * jy + c * jz + tx - bx
            wy = d * jx + f * jy + g * jz + ty - by
            wz = h * jx + i * jy + k * jz + tz - bz
            wd = wx * dx + wy * dy + wz * dz
            disc = wd * wd - (wx * wx + wy * wy + wz * wz) + l2
            discs.append(disc)
            u.append(wd - sigma * math.sqrt(disc) if disc > 0.0 else wd)
        return u, discs

    def inverse(self, table_top2room: npt.ArrayLike) -> np.ndarray:
        """Slider positions for a table-top pose; closed form, home branch, no clipping."""
        u, disc = self._solve(rigid_entries(table_top2room))
        error = self._solution_error(u, disc)
        if error is not None:
            raise error
        return np.array(u)

    def _solution_error(self, u: list[float], disc: list[float]) -> KinematicsError | None:
        for index, (_value, d, min_d) in enumerate(zip(u, disc, self._min_disc)):
            if d < min_d:
                if d < 0.0:
                    msg = f'pose out of reach: leg {JOINT_NAMES[index]} has no real solution'
                else:
                    cosine = math.sqrt(d) / self.leg_lengths_m[index]
                    msg = (
                        f'pose too close to a singularity: leg {JOINT_NAMES[index]} is at '
                        f'cos = {cosine:.3g} to its slide (at least {self.min_leg_slide_cosine:g})'
                    )
                return WorkspaceError(msg)
        for value, lim in zip(u, self.joint_limits):
            if not self._low <= value <= self._high:
                return JointLimitError(lim.name, value, lim.low, lim.high, lim.unit)
        return None

    def inverse_batch(self, table_top2room: npt.ArrayLike) -> np.ndarray:
        """Slider positions for n poses at once, shape (n, 6); refuses if any pose fails.

        Raises:
            InvalidPoseError, WorkspaceError, JointLimitError: naming the first bad pose.
        """
        poses = check_poses(table_top2room)
        u, disc = self.solve_batch(poses[:, :3, :3], poses[:, :3, 3])
        bad = (disc < self._min_disc).any(axis=1)
        bad |= ((u < self._low) | (u > self._high)).any(axis=1)
        if bad.any():
            index = int(np.flatnonzero(bad)[0])
            error = self._solution_error(u[index].tolist(), disc[index].tolist())
            assert error is not None
            error.args = (f'poses[{index}]: {error}',)
            raise error
        return u

    def solve_batch(self, rotation: np.ndarray, translation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u, disc) for rotations (n, 3, 3) and translations (n, 3), without checks.

        A negative disc marks a leg with no real solution (its u is then meaningless).
        """
        n = len(rotation)
        # With w_i = R·j_i + t - B_i (j_i = J_i0), expand w_i·d_i and |w_i|^2 so that every
        # term is one matrix product of the flattened R (n, 9) or t (n, 3) with constants:
        # d_i^T R j_i = R9 @ (d_i ⊗ j_i), t·(R j_i) = (R^T t)·j_i, B_i^T R j_i = R9 @ (B_i ⊗ j_i).
        r9 = rotation.reshape(n, 9)
        rt_t = np.einsum('nab,na->nb', rotation, translation)
        wd = r9 @ self._dj + translation @ self._d_t - self._bd
        ww = (self._jj + (translation * translation).sum(axis=1)[:, None]
              + 2.0 * (rt_t @ self._j0_t) - 2.0 * (r9 @ self._bj)
              - 2.0 * (translation @ self._b0_t) + self._bb)
        disc = wd * wd - ww + self.leg_lengths_sq_m2
        return wd - self.branch_signs * np.sqrt(np.maximum(disc, 0.0)), disc

    def jacobian_batch(
        self, rotation: np.ndarray, translation: np.ndarray, joints: np.ndarray
    ) -> np.ndarray:
        """du/dx for n poses (rotations (n, 3, 3), translations (n, 3)) and their joints (n, 6).

        Returns:
            Shape (n, 6, 6), as ``jacobian``. No checks: pass joints from ``solve_batch``.
        """
        r = np.einsum('nab,ib->nia', rotation, self.platform_joints_m)  # J_i - t
        v = r + translation[:, None, :] - self.base_joints_m - joints[..., None] * self.slide_directions
        vd = (v * self.slide_directions).sum(axis=-1)
        jacobians: np.ndarray = np.concatenate([v, np.cross(r, v)], axis=-1) / vd[..., None]
        return jacobians

    def forward_batch(
        self, joints: np.ndarray, rotation: np.ndarray, translation: np.ndarray, iterations: int = 3
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Newton's forward kinematics for n joint vectors from n seed poses, fixed iterations.

        For tracking a moving couch from its last pose (a few mm away), where three
        iterations reach rounding level; the caller checks the returned residual.

        Returns:
            (rotations (n, 3, 3), translations (n, 3), max |u(x) - joints| per pose (n,), m).
        """
        rotation, translation = rotation.copy(), translation.copy()
        for _ in range(iterations):
            u, _ = self.solve_batch(rotation, translation)
            jac = self.jacobian_batch(rotation, translation, u)
            step = np.linalg.solve(jac, (u - joints)[..., None])[..., 0]
            translation -= step[:, :3]
            rotation = Rotation.from_rotvec(-step[:, 3:]).as_matrix() @ rotation
        u, disc = self.solve_batch(rotation, translation)
        residual = np.where((disc < 0.0).any(axis=1), np.inf, np.abs(u - joints).max(axis=1))
        return rotation, translation, residual

    # ---------------------------------------------------------------- Jacobian

    def jacobian(self, table_top2room: npt.ArrayLike) -> np.ndarray:
        """du/dx at a pose, shape (6, 6): columns dt (m/m) then ω (m/rad), in ``iec_fixed``.

        Raises:
            InvalidPoseError, WorkspaceError: as ``inverse``.
        """
        e = rigid_entries(table_top2room)
        u, disc = self._solve(e)
        for index, d in enumerate(disc):
            if d < self._min_disc[index]:
                error = self._solution_error(u, disc)
                assert error is not None
                raise error
        return np.array(self._jacobian(e, u))

    def _jacobian(self, e: tuple[float, ...], u: list[float]) -> list[list[float]]:
        a, b, c, tx, d, f, g, ty, h, i, k, tz = e
        rows = []
        for (jx, jy, jz, bx, by, bz, dx, dy, dz, _, _), ui in zip(self._legs, u):
            rx = a * jx + b * jy + c * jz  # r = J - t
            ry = d * jx + f * jy + g * jz
            rz = h * jx + i * jy + k * jz
            vx = rx + tx - bx - ui * dx  # leg vector J - B
            vy = ry + ty - by - ui * dy
            vz = rz + tz - bz - ui * dz
            s = 1.0 / (vx * dx + vy * dy + vz * dz)
            rows.append([vx * s, vy * s, vz * s,
                         (ry * vz - rz * vy) * s, (rz * vx - rx * vz) * s, (rx * vy - ry * vx) * s])
        return rows

    def leg_vectors(self, table_top2room: npt.ArrayLike, joints: npt.ArrayLike) -> np.ndarray:
        """Leg vectors J_i - B_i, shape (6, 3), m, for a pose and its slider positions."""
        pose = check_pose(table_top2room)
        platform = self.platform_joints_m @ pose[:3, :3].T + pose[:3, 3]
        u = np.asarray(joints, dtype=np.float64)
        legs: np.ndarray = platform - self.base_joints_m - u[:, None] * self.slide_directions
        return legs

    # ---------------------------------------------------------------- forward

    def forward(
        self, joints: npt.ArrayLike, seed: npt.ArrayLike | None = None
    ) -> np.ndarray:
        """Table-top pose for slider positions, by Newton's method.

        The default seed is the linear estimate from the home Jacobian, x = J0^-1·u, which
        saves one or two iterations for poses near home; pass ``seed`` (a pose) to track
        a moving couch from its last pose.

        Raises:
            InvalidPoseError: a wrong shape or non-finite joints or seed.
            ConvergenceError: no convergence to ``FK_TOLERANCE_M`` in ``FK_MAX_ITERATIONS``.
            WorkspaceError: an iterate left the workspace (no real leg solution).
        """
        target = self.check_joints(joints, limits=False).tolist()
        if seed is None:
            x = self._home_jacobian_inverse @ np.asarray(target)
            rotation = _rotation_from_vector(x[3:]).tolist()
            t = x[:3].tolist()
        else:
            pose = check_pose(seed)
            rotation, t = pose[:3, :3].tolist(), pose[:3, 3].tolist()
        error = math.inf
        jacobian_inverse: np.ndarray | None = None
        for _ in range(FK_MAX_ITERATIONS):
            e = (*rotation[0], t[0], *rotation[1], t[1], *rotation[2], t[2])
            u, disc = self._solve(e)
            if min(disc) < 0.0:
                msg = f'forward kinematics of {target} m left the workspace'
                raise WorkspaceError(msg)
            residual = [ui - ti for ui, ti in zip(u, target)]
            error = max(map(abs, residual))
            converged = error < FK_TOLERANCE_M
            # The converged iterate is corrected once more, which takes the pose from within
            # J^-1·tolerance (up to 4e-12 m and rad here) to rounding. That step may use the
            # last iterate's J^-1: the pose has moved less than a micrometre since, and the
            # correction is below 1e-11 (a new factorization would cost a fifth of the FK).
            if not converged or jacobian_inverse is None:
                jacobian_inverse = np.linalg.inv(self._jacobian(e, u))
            step = jacobian_inverse.dot(residual).tolist()
            t = [t[0] - step[0], t[1] - step[1], t[2] - step[2]]
            rotation = _rotate([-w for w in step[3:]], rotation)
            if converged:
                out = np.eye(4)
                out[:3, :3] = rotation
                out[:3, 3] = t
                return out
        msg = (
            f'forward kinematics of {target} m did not converge in '
            f'{FK_MAX_ITERATIONS} iterations (residual {error:.3g} m)'
        )
        raise ConvergenceError(msg)

    def geometry(self) -> dict[str, Any]:
        """The parameters in use (SI)."""
        return {
            'source': self.origin,
            'platform_joints_m': self.platform_joints_m.tolist(),
            'base_joints_m': self.base_joints_m.tolist(),
            'slide_directions': self.slide_directions.tolist(),
            'leg_lengths_m': self.leg_lengths_m.tolist(),
            'min_leg_slide_cosine': self.min_leg_slide_cosine,
            'limits': {lim.name: lim.as_dict() for lim in self.joint_limits},
        }

