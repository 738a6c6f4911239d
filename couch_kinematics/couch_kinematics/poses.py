"""Poses, corrections and their angles, with the checks every model applies first.

A pose is a 4x4 homogeneous matrix ``table_top2room``: the table top's frame in
``iec_fixed`` (IEC 61217: +X right facing the gantry, +Y toward the gantry, +Z up; origin at
the isocentre). At the couch's zero position it is the identity. A setup correction is a
rigid transform in ``iec_fixed`` with ROS semantics p' = R·p + t applied to the table top,
so the pose after a correction from home is the correction itself.

Rotations are given to people as three angles in the intrinsic order Z, X', Y'':
isocentric (turntable) rotation about Z, then pitch about the new X', then roll about the
new Y'' (Litzenberg's eq. 1 and IEC 61217), i.e. R = Rz(rotation)·Rx(pitch)·Ry(roll).
Conversions use scipy's ``Rotation`` (sequence ``'ZXY'``; upper case means intrinsic).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from couch_kinematics.errors import InvalidPoseError

#: The intrinsic Euler sequence of corrections: isocentric rotation, pitch, roll.
EULER_SEQUENCE = 'ZXY'

#: Largest accepted max |R^T R - I| and |det R - 1| of a pose's rotation block.
ORTHONORMAL_TOLERANCE = 1e-9


def pose_from_correction(
    translation_m: npt.ArrayLike, rotation_rad: npt.ArrayLike
) -> np.ndarray:
    """Return the 4x4 pose for a correction given as translation and three angles.

    Args:
        translation_m: (3,) translation t in ``iec_fixed``, m.
        rotation_rad: (3,) angles (isocentric rotation about Z, pitch about X', roll
            about Y''), rad.

    Raises:
        InvalidPoseError: for a wrong shape or a non-finite value.
    """
    t = check_vector(translation_m, 3, 'translation', 'm')
    angles = check_vector(rotation_rad, 3, 'rotation angles', 'rad')
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler(EULER_SEQUENCE, angles).as_matrix()
    pose[:3, 3] = t
    return pose


def angles_from_rotation(rotation: npt.ArrayLike) -> np.ndarray:
    """Return (rotation, pitch, roll) in rad of a 3x3 rotation matrix (intrinsic Z, X', Y'').

    Pitch is returned in [-pi/2, pi/2]; the decomposition is unique away from |pitch| = 90°.
    """
    angles: np.ndarray = Rotation.from_matrix(np.asarray(rotation, dtype=np.float64)).as_euler(EULER_SEQUENCE)
    return angles


def check_vector(values: npt.ArrayLike, length: int, what: str, unit: str) -> np.ndarray:
    """Return ``values`` as a finite float64 array of shape (length,).

    Raises:
        InvalidPoseError: for another shape or a NaN / infinite entry.
    """
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as err:
        msg = f'{what}: expected {length} numbers in {unit}, got {values!r}'
        raise InvalidPoseError(msg) from err
    if array.shape != (length,):
        msg = f'{what}: expected shape ({length},), got {array.shape}'
        raise InvalidPoseError(msg)
    if not np.isfinite(array).all():
        index = int(np.flatnonzero(~np.isfinite(array))[0])
        msg = f'{what}[{index}] is {float(array[index])!r} {unit}; a finite value is required'
        raise InvalidPoseError(msg)
    return array


def rigid_entries(pose: npt.ArrayLike) -> tuple[float, ...]:
    """Validate a 4x4 rigid pose and return its 12 upper entries as floats.

    The order is (r00, r01, r02, t0, r10, r11, r12, t1, r20, r21, r22, t2). Checks work on
    Python floats rather than numpy arrays: for a single 4x4 matrix, numpy's per-call cost
    is several times that of the arithmetic (this is on the hot path of every IK).

    Raises:
        InvalidPoseError: for a wrong shape, a NaN or infinite entry, a rotation block that
            is not orthonormal with det +1, or a last row other than (0, 0, 0, 1).
    """
    try:
        m = np.asarray(pose, dtype=np.float64)
    except (TypeError, ValueError) as err:
        msg = f'pose: expected a 4x4 matrix of numbers, got {pose!r}'
        raise InvalidPoseError(msg) from err
    if m.shape != (4, 4):
        msg = f'pose: expected a 4x4 homogeneous matrix, got shape {m.shape}'
        raise InvalidPoseError(msg)
    row0, row1, row2, row3 = m.tolist()
    entries = (*row0, *row1, *row2)
    if not all(map(math.isfinite, entries)) or not all(map(math.isfinite, row3)):
        msg = f'pose has non-finite entries: {[row0, row1, row2, row3]}'
        raise InvalidPoseError(msg)
    a, b, c, _, d, e, f, _, g, h, i, _ = entries
    deviation = max(
        abs(a * a + d * d + g * g - 1.0),
        abs(b * b + e * e + h * h - 1.0),
        abs(c * c + f * f + i * i - 1.0),
        abs(a * b + d * e + g * h),
        abs(a * c + d * f + g * i),
        abs(b * c + e * f + h * i),
    )
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    if deviation > ORTHONORMAL_TOLERANCE or abs(det - 1.0) > ORTHONORMAL_TOLERANCE:
        msg = (
            f'pose rotation is not a rotation: max |R^T R - I| = {deviation:.3g}, '
            f'det R = {det:.12g} (tolerance {ORTHONORMAL_TOLERANCE:g})'
        )
        raise InvalidPoseError(msg)
    if row3 != [0.0, 0.0, 0.0, 1.0]:
        msg = f'pose last row must be [0, 0, 0, 1], got {row3}'
        raise InvalidPoseError(msg)
    return entries


def check_pose(pose: npt.ArrayLike) -> np.ndarray:
    """Return a 4x4 rigid pose as float64, refusing anything that is not one.

    Raises:
        InvalidPoseError: as ``rigid_entries``.
    """
    rigid_entries(pose)
    return np.asarray(pose, dtype=np.float64)


def check_poses(poses: npt.ArrayLike) -> np.ndarray:
    """Return a batch of 4x4 rigid poses, shape (n, 4, 4), refusing any that is not one.

    Raises:
        InvalidPoseError: naming the index of the first bad pose.
    """
    m = np.asarray(poses, dtype=np.float64)
    if m.ndim != 3 or m.shape[1:] != (4, 4):
        msg = f'poses: expected shape (n, 4, 4), got {m.shape}'
        raise InvalidPoseError(msg)
    # One contiguous row per matrix entry: the checks below then run on contiguous arrays.
    cols = m.reshape(len(m), 16).T.copy()
    bad = ~np.isfinite(cols).all(axis=0)
    a, b, c, d, e, f, g, h, i = cols[[0, 1, 2, 4, 5, 6, 8, 9, 10]]
    deviation = np.abs(a * a + d * d + g * g - 1.0)
    for term in (b * b + e * e + h * h - 1.0, c * c + f * f + i * i - 1.0,
                 a * b + d * e + g * h, a * c + d * f + g * i, b * c + e * f + h * i):
        np.maximum(deviation, np.abs(term), out=deviation)
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    bad |= (deviation > ORTHONORMAL_TOLERANCE) | (np.abs(det - 1.0) > ORTHONORMAL_TOLERANCE)
    bad |= (cols[12] != 0.0) | (cols[13] != 0.0) | (cols[14] != 0.0) | (cols[15] != 1.0)
    if bad.any():
        index = int(np.flatnonzero(bad)[0])
        try:
            rigid_entries(m[index])
        except InvalidPoseError as err:
            msg = f'poses[{index}]: {err}'
            raise InvalidPoseError(msg) from err
    return m


def pose_residual(a2room: np.ndarray, b2room: np.ndarray) -> tuple[float, float]:
    """Return (translation in m, rotation angle in rad) between two poses."""
    translation_m = float(np.linalg.norm(a2room[:3, 3] - b2room[:3, 3]))
    relative = a2room[:3, :3].T @ b2room[:3, :3]
    # arccos of the trace loses precision near zero; the rotation vector does not.
    rotation_rad = float(np.linalg.norm(Rotation.from_matrix(relative).as_rotvec()))
    return translation_m, rotation_rad


def rot_x(angle_rad: float) -> np.ndarray:
    """3x3 rotation about X."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    """3x3 rotation about Y."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    """3x3 rotation about Z."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pose_bringing_target_to_isocentre(
    target_m: npt.ArrayLike, rotation: npt.ArrayLike
) -> np.ndarray:
    """The table-top pose that puts a target at the isocentre with a given orientation.

    Args:
        target_m: (3,) the target's position in ``table_top`` (= ``iec_fixed`` at home), m.
        rotation: (3, 3) the table top's orientation in ``iec_fixed``.

    Returns:
        table_top2room with R = ``rotation`` and t = -R·target, so that the target lands on
        the isocentre (the origin of ``iec_fixed``).
    """
    target = check_vector(target_m, 3, 'target', 'm')
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = -np.asarray(rotation, dtype=np.float64) @ target
    rigid_entries(pose)
    return pose
