"""Flanz's serial PPS: the A_i chain, closed-form IK, Table 1 limits, analytic cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from couch_kinematics.errors import InvalidPoseError, JointLimitError
from couch_kinematics.poses import pose_bringing_target_to_isocentre, pose_from_correction
from couch_kinematics.pps import SerialPPS

from .conftest import DEG, assert_round_trip  # type: ignore[import-not-found]

PPS = SerialPPS()


def test_round_trip_over_thousands_of_poses(random_poses) -> None:  # noqa: ANN001
    assert_round_trip(PPS, random_poses(4000, [1.0, 0.6, 0.25], [89.9, 2.99, 2.99], seed=3))


def test_chain_is_the_identity_at_zero() -> None:
    np.testing.assert_allclose(PPS.forward(np.zeros(6)), np.eye(4), atol=1e-15)
    assert len(PPS.frames(np.zeros(6))) == 7


def test_pure_translation_moves_only_the_translation_axes() -> None:
    joints = PPS.inverse(pose_from_correction([0.3, -0.2, 0.1], [0.0, 0.0, 0.0]))
    np.testing.assert_allclose(joints, [0.3, -0.2, 0.1, 0.0, 0.0, 0.0], atol=1e-15)


def test_pure_isocentric_rotation_moves_only_the_rotary_axis() -> None:
    joints = PPS.inverse(pose_from_correction([0.0, 0.0, 0.0], [60.0 * DEG, 0.0, 0.0]))
    np.testing.assert_allclose(joints, [0.0, 0.0, 0.0, 60.0 * DEG, 0.0, 0.0], atol=1e-15)


def test_isocentric_rotation_of_an_off_axis_target_needs_the_translation_axes() -> None:
    # Flanz: isocentric rotation of a target on the couch uses compound motions.
    target = np.array([0.0, -0.3, 0.0])
    start = PPS.inverse(pose_bringing_target_to_isocentre(target, np.eye(3)))
    rotation = Rotation.from_euler('Z', 30.0 * DEG).as_matrix()
    turned = PPS.inverse(pose_bringing_target_to_isocentre(target, rotation))
    assert turned[3] == pytest.approx(30.0 * DEG)
    moved = np.abs(turned[:2] - start[:2])
    assert (moved > 0.01).all()
    np.testing.assert_allclose((PPS.forward(turned) @ [*target, 1.0])[:3], 0.0, atol=1e-15)


def test_strokes_are_table_1() -> None:
    strokes = [lim.high - lim.low for lim in PPS.joint_limits[:3]]
    np.testing.assert_allclose(strokes, [2.256, 1.473, 0.56])
    assert PPS.joint_limits[3].high == pytest.approx(90 * DEG)
    assert SerialPPS(handling=True).joint_limits[3].high == pytest.approx(180 * DEG)
    assert PPS.joint_limits[4].high == pytest.approx(3 * DEG)
    assert PPS.joint_limits[5].low == pytest.approx(-3 * DEG)


@pytest.mark.parametrize(
    ('translation', 'angles_deg', 'joint', 'unit'),
    [
        ([1.2, 0.0, 0.0], [0.0, 0.0, 0.0], 'lateral', 'm'),
        ([0.0, -0.8, 0.0], [0.0, 0.0, 0.0], 'longitudinal', 'm'),
        ([0.0, 0.0, 0.3], [0.0, 0.0, 0.0], 'vertical', 'm'),
        ([0.0, 0.0, 0.0], [120.0, 0.0, 0.0], 'rotation', 'rad'),
        ([0.0, 0.0, 0.0], [0.0, 3.5, 0.0], 'pitch', 'rad'),
        ([0.0, 0.0, 0.0], [0.0, 0.0, -3.5], 'roll', 'rad'),
    ],
)
def test_each_limit_is_refused(translation: list[float], angles_deg: list[float], joint: str,
                               unit: str) -> None:
    with pytest.raises(JointLimitError, match=rf'^{joint} = .* {unit} is outside its limit'):
        PPS.inverse(pose_from_correction(translation, np.radians(angles_deg)))


def test_handling_range_allows_a_half_turn() -> None:
    pose = pose_from_correction([0.0, 0.0, 0.0], [170.0 * DEG, 0.0, 0.0])
    assert SerialPPS(handling=True).inverse(pose)[3] == pytest.approx(170.0 * DEG)


def test_nan_pose_is_refused() -> None:
    pose = np.eye(4)
    pose[1, 3] = math.nan
    with pytest.raises(InvalidPoseError, match='non-finite'):
        PPS.inverse(pose)
