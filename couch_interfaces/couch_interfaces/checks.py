"""Validation of plain values at the boundary: each ``check_*`` returns the cleaned value.

Plain numpy, no ROS imports. Error messages say what was expected and what arrived.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from couch_interfaces.errors import (
    ArrayLengthError,
    FrameIdError,
    JointNameError,
    NonFiniteError,
    NonRigidError,
    QuaternionNormError,
    StampError,
)
from couch_interfaces.quoting import quoted

#: Largest accepted | ||q|| - 1 | of an incoming quaternion; within it, q is renormalized.
#: 1e-6 admits quaternions that passed through float32 (about 1e-7 relative error) and
#: refuses anything that is not a rotation.
QUATERNION_NORM_TOLERANCE = 1e-6

#: Default largest age of an incoming command stamp, in s.
DEFAULT_MAX_AGE_S = 0.5

#: Largest accepted lead of a stamp over the receiver's clock, in s (clock skew between
#: processes on one machine is far below this; more means a wrong clock).
MAX_FUTURE_S = 0.05


def check_finite_vector(
    values: npt.ArrayLike, length: int, what: str, unit: str = ''
) -> np.ndarray:
    """Return ``values`` as a float64 array of shape (length,) with finite entries.

    Raises:
        ArrayLengthError: if the shape is not (length,).
        NonFiniteError: if an entry is NaN or infinite.
    """
    array = np.asarray(values, dtype=np.float64)
    if array.shape != (length,):
        msg = f'{what}: expected shape ({length},), got {array.shape}'
        raise ArrayLengthError(msg)
    bad = ~np.isfinite(array)
    if bad.any():
        index = int(np.flatnonzero(bad)[0])
        suffix = f' {unit}' if unit else ''
        msg = f'{what}[{index}] is {float(array[index])!r}{suffix}; a finite value is required'
        raise NonFiniteError(msg)
    return array


def check_unit_quaternion(
    quaternion_xyzw: npt.ArrayLike, tolerance: float = QUATERNION_NORM_TOLERANCE
) -> np.ndarray:
    """Return the quaternion (x, y, z, w), shape (4,), renormalized to unit length.

    Raises:
        ArrayLengthError: if the shape is not (4,).
        NonFiniteError: if a component is NaN or infinite.
        QuaternionNormError: if | ||q|| - 1 | exceeds ``tolerance``.
    """
    q = check_finite_vector(quaternion_xyzw, 4, 'quaternion (x, y, z, w)')
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > tolerance:
        msg = (
            f'quaternion (x, y, z, w) = {q.tolist()} has norm {norm!r}; '
            f'expected 1 within {tolerance:g}'
        )
        raise QuaternionNormError(msg)
    return q / norm


def check_joint_names(
    names: Sequence[str], expected: Sequence[str], what: str = 'joint names'
) -> tuple[str, ...]:
    """Return ``names`` as a tuple if it holds exactly the ``expected`` names, in any order.

    Raises:
        JointNameError: naming the duplicated, unknown or missing joints.
    """
    names = tuple(names)
    duplicates = sorted(n for n, count in Counter(names).items() if count > 1)
    if duplicates:
        msg = f'{what}: duplicated {duplicates}'
        raise JointNameError(msg)
    unknown = [n for n in names if n not in expected]
    if unknown:
        msg = f'{what}: unknown {unknown}; expected {list(expected)}'
        raise JointNameError(msg)
    missing = [n for n in expected if n not in names]
    if missing:
        msg = f'{what}: missing {missing}; expected {list(expected)}'
        raise JointNameError(msg)
    return names


def check_frame_id(actual: str, expected: str, what: str = 'header.frame_id') -> str:
    """Return ``actual`` if it equals ``expected``.

    Raises:
        FrameIdError: otherwise.
    """
    if actual != expected:
        msg = f'{what} is {quoted(actual)}; expected {expected!r}'
        raise FrameIdError(msg)
    return actual


def check_stamp(
    stamp_ns: int,
    *,
    now_ns: int | None,
    max_age_s: float = DEFAULT_MAX_AGE_S,
    max_future_s: float = MAX_FUTURE_S,
) -> int:
    """Return ``stamp_ns`` if it is set and, when ``now_ns`` is given, recent.

    Args:
        stamp_ns: the stamp, in ns since the clock's epoch.
        now_ns: the receiver's clock, in ns; ``None`` checks only that the stamp is set
            (for offline data such as bags).
        max_age_s: largest accepted age ``now - stamp``, in s.
        max_future_s: largest accepted lead ``stamp - now``, in s.

    Raises:
        StampError: for a zero, negative, stale or future stamp.
    """
    if stamp_ns <= 0:
        msg = f'header.stamp is {stamp_ns} ns; a set (non-zero) stamp is required'
        raise StampError(msg)
    if now_ns is not None:
        age_s = (now_ns - stamp_ns) * 1e-9
        if age_s > max_age_s:
            msg = f'header.stamp is {age_s:.6f} s old; at most {max_age_s:g} s is accepted'
            raise StampError(msg)
        if -age_s > max_future_s:
            msg = (
                f'header.stamp is {-age_s:.6f} s in the future; '
                f'at most {max_future_s:g} s is accepted'
            )
            raise StampError(msg)
    return stamp_ns


#: Largest accepted deviation of R^T R from the identity, and of det R from 1.
ORTHONORMAL_TOLERANCE = 1e-9


def check_rigid_matrix(matrix: npt.ArrayLike) -> np.ndarray:
    """Return a 4x4 homogeneous rigid transform as float64, shape (4, 4).

    Raises:
        ArrayLengthError: if the shape is not (4, 4).
        NonFiniteError: if an entry is NaN or infinite.
        NonRigidError: if the rotation block is not orthonormal with det +1, or the last
            row is not (0, 0, 0, 1).
    """
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4):
        msg = f'rigid transform: expected shape (4, 4), got {m.shape}'
        raise ArrayLengthError(msg)
    check_finite_vector(m.ravel(), 16, 'rigid transform entries')
    rotation = m[:3, :3]
    deviation = float(np.max(np.abs(rotation.T @ rotation - np.eye(3))))
    det = float(np.linalg.det(rotation))
    if deviation > ORTHONORMAL_TOLERANCE or abs(det - 1.0) > ORTHONORMAL_TOLERANCE:
        msg = (
            f'rotation block is not a rotation: max |R^T R - I| = {deviation:.3g}, '
            f'det R = {det!r} (tolerance {ORTHONORMAL_TOLERANCE:g})'
        )
        raise NonRigidError(msg)
    if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
        msg = f'last row of a rigid transform must be [0, 0, 0, 1], got {m[3].tolist()}'
        raise NonRigidError(msg)
    return m
