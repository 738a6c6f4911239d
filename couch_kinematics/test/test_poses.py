"""Corrections, angles and the pose checks every model applies first."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from couch_kinematics.errors import InvalidPoseError
from couch_kinematics.poses import (
    angles_from_rotation,
    check_pose,
    check_poses,
    pose_bringing_target_to_isocentre,
    pose_from_correction,
    pose_residual,
)


def _rx(a: float) -> np.ndarray:
    return Rotation.from_euler('x', a).as_matrix()


def _ry(a: float) -> np.ndarray:
    return Rotation.from_euler('y', a).as_matrix()


def _rz(a: float) -> np.ndarray:
    return Rotation.from_euler('z', a).as_matrix()


def test_angles_are_intrinsic_z_x_y() -> None:
    rot, pitch, roll = 0.3, -0.04, 0.05
    pose = pose_from_correction([0.01, 0.02, 0.03], [rot, pitch, roll])
    np.testing.assert_allclose(pose[:3, :3], _rz(rot) @ _rx(pitch) @ _ry(roll), atol=1e-15)
    np.testing.assert_array_equal(pose[:3, 3], [0.01, 0.02, 0.03])


def test_correction_moves_points_as_r_p_plus_t() -> None:
    pose = pose_from_correction([0.0, 0.0, 0.01], [math.pi / 2, 0.0, 0.0])
    # A point 1 m toward the gantry, turned 90° counter-clockwise seen from above, goes to -X.
    np.testing.assert_allclose(pose @ [0.0, 1.0, 0.0, 1.0], [-1.0, 0.0, 0.01, 1.0], atol=1e-15)


@pytest.mark.parametrize('seed', range(10))
def test_angles_round_trip(seed: int) -> None:
    angles = np.random.default_rng(seed).uniform(-1.2, 1.2, 3)
    pose = pose_from_correction([0.0, 0.0, 0.0], angles)
    np.testing.assert_allclose(angles_from_rotation(pose[:3, :3]), angles, atol=1e-14)


@pytest.mark.parametrize(
    ('pose', 'pattern'),
    [
        (np.eye(3), r'4x4 homogeneous matrix, got shape \(3, 3\)'),
        (np.full((4, 4), np.nan), 'non-finite'),
        (np.diag([1.0, 1.0, 1.001, 1.0]), 'not a rotation'),
        (np.diag([1.0, -1.0, 1.0, 1.0]), r'det R = -1'),
        (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0.5, 0, 1.0]]), 'last row'),
        ('not a matrix', 'matrix of numbers'),
    ],
)
def test_bad_pose_is_refused(pose: object, pattern: str) -> None:
    with pytest.raises(InvalidPoseError, match=pattern):
        check_pose(pose)


def test_nan_in_correction_is_refused() -> None:
    with pytest.raises(InvalidPoseError, match=r'translation\[1\] is nan m'):
        pose_from_correction([0.0, math.nan, 0.0], [0.0, 0.0, 0.0])
    with pytest.raises(InvalidPoseError, match=r'rotation angles\[2\] is inf rad'):
        pose_from_correction([0.0, 0.0, 0.0], [0.0, 0.0, math.inf])
    with pytest.raises(InvalidPoseError, match=r'expected shape \(3,\), got \(2,\)'):
        pose_from_correction([0.0, 0.0], [0.0, 0.0, 0.0])


def test_batch_check_names_the_bad_pose() -> None:
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[3, 0, 0] = 2.0
    with pytest.raises(InvalidPoseError, match=r'poses\[3\]: pose rotation is not a rotation'):
        check_poses(poses)
    poses[3, 0, 0] = math.nan
    with pytest.raises(InvalidPoseError, match=r'poses\[3\]: pose has non-finite'):
        check_poses(poses)
    with pytest.raises(InvalidPoseError, match=r'expected shape \(n, 4, 4\)'):
        check_poses(np.eye(4))


def test_target_is_brought_to_the_isocentre() -> None:
    rotation = Rotation.from_euler('ZXY', [0.4, 0.02, -0.01]).as_matrix()
    target = np.array([0.05, -0.3, 0.1])
    pose = pose_bringing_target_to_isocentre(target, rotation)
    np.testing.assert_allclose((pose @ [*target, 1.0])[:3], 0.0, atol=1e-15)
    np.testing.assert_array_equal(pose[:3, :3], rotation)


def test_residual_of_a_small_rotation_is_exact() -> None:
    a = pose_from_correction([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    b = pose_from_correction([0.0, 0.0, 3e-10], [1e-10, 0.0, 0.0])
    translation_m, rotation_rad = pose_residual(a, b)
    assert translation_m == pytest.approx(3e-10, rel=1e-6)
    assert rotation_rad == pytest.approx(1e-10, rel=1e-6)
