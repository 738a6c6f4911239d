"""Flanz et al.'s accuracy model of the serial PPS: error matrices, error sums, calibration.

At the origin of each joint frame F_i (i = 1 … 6) the engineering errors combine into six
generalized errors e_i = (δx, δy, δz, εx, εy, εz): a translation δ (m) and a small rotation
ε (rad, as a rotation vector), both in F_i. They form the 4x4 error matrix
E_i = Trans(δ)·Rot(ε), and the pose with errors is the product of the A's and E's:

    table_top2room = A1·E1·A2·E2·A3·E3·A4·E4·A5·E5·A6·E6·A7

An error *source* contributes to one generalized error as a polynomial in that frame's own
joint (a constant for a mounting angle, a linear term for a screw-pitch error, a quadratic
one for rail curvature). Sources are either repeatable (same value and sign at a given
configuration; a calibration can remove them) or random (backlash, clearances). Flanz's
Table 3 sums them four ways at the treatment point, over a grid of configurations:

- repeatable, absolute sum: Σ|Δp_k| (the worst case),
- repeatable, arithmetic sum: |Σ Δp_k| (accuracy with no calibration),
- repeatable, RMS of the part smaller than the measurement accuracy (accuracy after
  calibration: that part cannot be measured, so it cannot be corrected),
- random, RMS (repeatability),

where Δp_k is the treatment-point displacement that source k alone causes.
``identify_errors`` fits the generalized errors' polynomial coefficients to measured poses
by least squares (scipy.optimize.least_squares), and ``corrected_joints`` then solves for
the joints that put the table top where it was wanted under the identified errors.
"""

from __future__ import annotations

import enum
import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from couch_kinematics.errors import ConvergenceError, GeometryError
from couch_kinematics.geometry import load_geometry
from couch_kinematics.pps import SerialPPS

COMPONENTS = ('dx', 'dy', 'dz', 'ex', 'ey', 'ez')
#: Unit of each generalized error component.
COMPONENT_UNITS = ('m', 'm', 'm', 'rad', 'rad', 'rad')


class SourceKind(enum.Enum):
    """Whether an error source is reproducible at a given configuration."""

    REPEATABLE = 'repeatable'
    RANDOM = 'random'


@dataclass(frozen=True)
class ErrorSource:
    """One engineering error source, as its contribution to one generalized error.

    Attributes:
        name: what it is, e.g. ``'lateral rail curvature (vertical)'``.
        frame: 1 … 6, the frame F_i whose error matrix E_i it enters.
        component: one of ``COMPONENTS``.
        coefficients: value = c0 + c1·q + c2·q² …, with q the frame's joint (m or rad),
            in the component's unit (m or rad). For a random source, its standard deviation.
        kind: repeatable or random.
    """

    name: str
    frame: int
    component: str
    coefficients: tuple[float, ...]
    kind: SourceKind = SourceKind.REPEATABLE

    def __post_init__(self) -> None:
        if not 1 <= self.frame <= 6:
            msg = f'error source {self.name!r}: frame {self.frame} is not in 1..6'
            raise GeometryError(msg)
        if self.component not in COMPONENTS:
            msg = f'error source {self.name!r}: component {self.component!r} not in {COMPONENTS}'
            raise GeometryError(msg)
        if not self.coefficients or not all(math.isfinite(c) for c in self.coefficients):
            msg = f'error source {self.name!r}: coefficients {self.coefficients!r} must be finite'
            raise GeometryError(msg)

    def value(self, joints: np.ndarray) -> np.ndarray:
        """The generalized error this source adds, for joints of shape (..., 6)."""
        q = np.asarray(joints)[..., self.frame - 1]
        # Never sum()'s start 0: the coefficients are not empty (checked above).
        return cast(np.ndarray, sum(c * q**k for k, c in enumerate(self.coefficients)))


def error_matrices(errors: npt.ArrayLike) -> np.ndarray:
    """E_i = Trans(δ)·Rot(ε) for generalized errors of shape (..., 6, 6) → (..., 6, 4, 4)."""
    e = np.asarray(errors, dtype=np.float64)
    out = np.zeros((*e.shape[:-1], 4, 4))
    rotvec = np.ascontiguousarray(e[..., 3:]).reshape(-1, 3)  # scipy needs a writable copy
    out[..., :3, :3] = Rotation.from_rotvec(rotvec).as_matrix().reshape(
        *e.shape[:-1], 3, 3
    )
    out[..., :3, 3] = e[..., :3]
    out[..., 3, 3] = 1.0
    return out


def pose_with_errors(pps: SerialPPS, joints: npt.ArrayLike, errors: npt.ArrayLike) -> np.ndarray:
    """A1·E1·…·A6·E6·A7 for joints (m, 6) and generalized errors (m, 6, 6) or (6, 6).

    Returns:
        Poses, shape (m, 4, 4).
    """
    frames = pps.chain(joints)
    e = error_matrices(np.broadcast_to(errors, (len(frames), 6, 6)))
    pose = frames[:, 0] @ e[:, 0]
    for i in range(1, 6):
        pose = pose @ frames[:, i] @ e[:, i]
    end: np.ndarray = pose @ frames[:, 6]
    return end


@dataclass(frozen=True)
class ErrorBudget:
    """The error sources of a PPS and the accuracy of the measurements that calibrate it."""

    sources: tuple[ErrorSource, ...]
    measurement_accuracy_m: float = 5e-5
    measurement_accuracy_rad: float = 2e-5
    origin: str = ''

    @classmethod
    def load(cls, path: str | Path | None = None) -> ErrorBudget:
        """Read an error budget YAML file (None: the packaged ``pps_errors.yaml``).

        Raises:
            GeometryError: a malformed file or source.
        """
        data, origin = load_geometry(path, 'pps_errors.yaml')
        try:
            sources = tuple(
                ErrorSource(
                    name=str(item['name']),
                    frame=int(item['frame']),
                    component=str(item['component']),
                    coefficients=tuple(float(c) for c in item['coefficients']),
                    kind=SourceKind(item.get('kind', 'repeatable')),
                )
                for item in data['sources']
            )
            return cls(
                sources=sources,
                measurement_accuracy_m=float(data['measurement_accuracy_m']),
                measurement_accuracy_rad=float(data['measurement_accuracy_rad']),
                origin=origin,
            )
        except (KeyError, TypeError, ValueError) as err:
            msg = f'{origin}: malformed error budget: {err}'
            raise GeometryError(msg) from err

    def generalized_errors(
        self, joints: npt.ArrayLike, kind: SourceKind = SourceKind.REPEATABLE
    ) -> np.ndarray:
        """Sum of the sources of ``kind`` as generalized errors, shape (m, 6, 6)."""
        q = np.atleast_2d(np.asarray(joints, dtype=np.float64))
        errors = np.zeros((len(q), 6, 6))
        for source in self.sources:
            if source.kind is kind:
                errors[:, source.frame - 1, COMPONENTS.index(source.component)] += source.value(q)
        return errors


def workspace_grid(pps: SerialPPS) -> np.ndarray:
    """Flanz's 189 configurations: 3 lateral × 3 longitudinal × 3 vertical × 7 rotary.

    Each translation at its low end, middle and high end; the rotary axis at -90° … 90° in
    30° steps; pitch and roll zero. Shape (189, 6).
    """
    lat, lon, ver, rot = pps.joint_limits[:4]
    axes = [np.linspace(lim.low, lim.high, 3) for lim in (lat, lon, ver)]
    rotary = np.linspace(max(rot.low, -math.pi / 2), min(rot.high, math.pi / 2), 7)
    return np.array([[*xyz, r, 0.0, 0.0] for *xyz, r in itertools.product(*axes, rotary)])


@dataclass(frozen=True)
class ErrorSums:
    """Treatment-point errors of Table 3's four kinds, m: the largest over the grid."""

    absolute_sum_m: float
    arithmetic_sum_m: float
    calibrated_rms_m: float
    repeatability_rms_m: float
    configurations: int
    per_configuration: dict[str, np.ndarray] = field(repr=False, default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """The four figures (m) and the grid size, for JSON output."""
        return {
            'absolute_sum_m': self.absolute_sum_m,
            'arithmetic_sum_m': self.arithmetic_sum_m,
            'calibrated_rms_m': self.calibrated_rms_m,
            'repeatability_rms_m': self.repeatability_rms_m,
            'configurations': self.configurations,
        }


def source_contributions(
    pps: SerialPPS, budget: ErrorBudget, joints: npt.ArrayLike, *, unmeasurable: bool = False
) -> np.ndarray:
    """Treatment-point displacement caused by each source alone, shape (k, m, 3), m.

    With ``unmeasurable``, each repeatable source is reduced to the part of it below the
    measurement accuracy (in its own unit), which a calibration cannot remove.
    """
    q = np.atleast_2d(np.asarray(joints, dtype=np.float64))
    nominal = pose_with_errors(pps, q, np.zeros((6, 6)))[:, :3, 3]
    out = np.zeros((len(budget.sources), len(q), 3))
    for k, source in enumerate(budget.sources):
        errors = np.zeros((len(q), 6, 6))
        value = source.value(q)
        if unmeasurable and source.kind is SourceKind.REPEATABLE:
            unit = COMPONENT_UNITS[COMPONENTS.index(source.component)]
            accuracy = budget.measurement_accuracy_m if unit == 'm' else budget.measurement_accuracy_rad
            value = np.sign(value) * np.minimum(np.abs(value), accuracy)
        errors[:, source.frame - 1, COMPONENTS.index(source.component)] = value
        out[k] = pose_with_errors(pps, q, errors)[:, :3, 3] - nominal
    return out


def error_sums(pps: SerialPPS, budget: ErrorBudget, joints: npt.ArrayLike | None = None) -> ErrorSums:
    """Table 3's four error kinds at the treatment point, worst over ``joints`` (default grid)."""
    q = workspace_grid(pps) if joints is None else np.atleast_2d(joints)
    repeatable = np.array([s.kind is SourceKind.REPEATABLE for s in budget.sources])
    all_parts = source_contributions(pps, budget, q)
    unmeasurable = source_contributions(pps, budget, q, unmeasurable=True)
    rep, rnd = all_parts[repeatable], all_parts[~repeatable]
    per = {
        'absolute_sum_m': np.linalg.norm(np.abs(rep).sum(axis=0), axis=1),
        'arithmetic_sum_m': np.linalg.norm(rep.sum(axis=0), axis=1),
        'calibrated_rms_m': np.sqrt((unmeasurable[repeatable] ** 2).sum(axis=(0, 2))),
        'repeatability_rms_m': np.sqrt((rnd**2).sum(axis=(0, 2))),
    }
    return ErrorSums(
        **{key: float(values.max()) for key, values in per.items()},
        configurations=len(q),
        per_configuration=per,
    )


# -------------------------------------------------------------------- calibration


@dataclass(frozen=True)
class IdentifiedErrors:
    """Generalized errors fitted as polynomials in each frame's joint.

    Attributes:
        coefficients: shape (6 frames, 6 components, degree + 1), SI.
        rms_residual_m: RMS of the fit's position residuals, m.
    """

    coefficients: np.ndarray
    rms_residual_m: float

    def generalized_errors(self, joints: npt.ArrayLike) -> np.ndarray:
        """The fitted generalized errors at joints (m, 6), shape (m, 6, 6)."""
        q = np.atleast_2d(np.asarray(joints, dtype=np.float64))
        powers = q[:, :, None] ** np.arange(self.coefficients.shape[2])  # (m, 6, d+1)
        values: np.ndarray = np.einsum('fcd,mfd->mfc', self.coefficients, powers)
        return values


#: Orientation residuals are weighted as displacements at this distance (m per rad).
ORIENTATION_WEIGHT_M = 1.0


def _pose_residuals(predicted: np.ndarray, measured: np.ndarray) -> np.ndarray:
    position = predicted[:, :3, 3] - measured[:, :3, 3]
    relative = np.einsum('nji,njk->nik', measured[:, :3, :3], predicted[:, :3, :3])
    rotation = Rotation.from_matrix(relative).as_rotvec() * ORIENTATION_WEIGHT_M
    return np.concatenate([position, rotation], axis=1).ravel()


def identify_errors(
    pps: SerialPPS, joints: npt.ArrayLike, measured_poses: npt.ArrayLike, degree: int = 2
) -> IdentifiedErrors:
    """Fit the generalized errors to measured table-top poses by least squares.

    Args:
        pps: the nominal kinematics.
        joints: the configurations measured, shape (m, 6).
        measured_poses: the poses measured there (e.g. by a laser tracker), (m, 4, 4).
        degree: polynomial degree of each generalized error in its frame's joint.

    Raises:
        ConvergenceError: the least-squares fit did not converge.
    """
    q = np.atleast_2d(np.asarray(joints, dtype=np.float64))
    measured = np.asarray(measured_poses, dtype=np.float64)
    shape = (6, 6, degree + 1)

    def residuals(x: np.ndarray) -> np.ndarray:
        model = IdentifiedErrors(x.reshape(shape), 0.0)
        return _pose_residuals(pose_with_errors(pps, q, model.generalized_errors(q)), measured)

    result = least_squares(residuals, np.zeros(math.prod(shape)), method='trf', x_scale=1e-4,
                           xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200)
    if result.status <= 0:
        msg = f'error identification did not converge: {result.message}'
        raise ConvergenceError(msg)
    position = result.fun.reshape(-1, 6)[:, :3]
    return IdentifiedErrors(result.x.reshape(shape), float(np.sqrt((position**2).mean() * 3)))


def corrected_joints(
    pps: SerialPPS,
    errors: IdentifiedErrors,
    table_top2room: npt.ArrayLike,
    *,
    tolerance_m: float = 1e-10,
    max_iterations: int = 20,
) -> np.ndarray:
    """Joints that put the table top at ``table_top2room`` under the identified errors.

    Newton's method from the nominal inverse kinematics, with a finite-difference Jacobian
    of the pose with errors.

    Raises:
        JointLimitError, InvalidPoseError: as ``SerialPPS.inverse``, for the target or the
            corrected joints.
        ConvergenceError: no convergence in ``max_iterations``.
    """
    target = np.asarray(table_top2room, dtype=np.float64)
    q = pps.inverse(target)
    step_size = 1e-7
    for _ in range(max_iterations):
        trial = q + np.vstack([np.zeros(6), np.eye(6) * step_size])
        poses = pose_with_errors(pps, trial, errors.generalized_errors(trial))
        r = _pose_residuals(poses, np.broadcast_to(target, poses.shape)).reshape(7, 6)
        if np.abs(r[0]).max() < tolerance_m:
            return pps.check_joints(q)
        jac = (r[1:] - r[0]).T / step_size
        q = q - np.linalg.solve(jac, r[0])
    msg = f'software correction did not converge in {max_iterations} iterations'
    raise ConvergenceError(msg)
