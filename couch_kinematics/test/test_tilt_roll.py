"""Litzenberg's tilt-and-roll table: eq. 1-6, round trips, refusals, calibration."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from couch_kinematics.calibration import calibrate_top_mounts, mount_sensitivity
from couch_kinematics.errors import (
    ConvergenceError,
    GeometryError,
    InvalidPoseError,
    JointLimitError,
    WorkspaceError,
)
from couch_kinematics.geometry import load_geometry
from couch_kinematics.poses import pose_from_correction
from couch_kinematics.tilt_roll import TiltRollTable

from .conftest import DEG, assert_round_trip  # type: ignore[import-not-found]

TABLE = TiltRollTable()


def test_round_trip_over_thousands_of_poses(random_poses) -> None:  # noqa: ANN001
    assert_round_trip(TABLE, random_poses(4000, 0.1, [90.0, 4.99, 4.99], seed=1))


def test_pure_translation_moves_only_the_pedestal() -> None:
    joints = TABLE.inverse(pose_from_correction([0.012, -0.034, 0.021], [0.0, 0.0, 0.0]))
    np.testing.assert_allclose(joints, [0.012, -0.034, 0.021, 0.0, 0.0, 0.0], atol=1e-15)


def test_pure_isocentric_rotation_moves_only_the_turntable() -> None:
    joints = TABLE.inverse(pose_from_correction([0.0, 0.0, 0.0], [0.7, 0.0, 0.0]))
    np.testing.assert_allclose(joints, [0.0, 0.0, 0.0, 0.7, 0.0, 0.0], atol=1e-15)


def test_equations_4_and_6_by_hand() -> None:
    alpha, gamma, beta = 3.0 * DEG, -2.0 * DEG, 10.0 * DEG
    t = np.array([0.005, -0.01, 0.002])
    joints = TABLE.inverse(pose_from_correction(t, [beta, alpha, gamma]))
    ca, sa, cg, sg = math.cos(alpha), math.sin(alpha), math.cos(gamma), math.sin(gamma)
    tilt_roll = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]]) @ np.array(
        [[cg, 0, sg], [0, 1, 0], [-sg, 0, cg]])
    turn = np.array([[math.cos(beta), -math.sin(beta), 0], [math.sin(beta), math.cos(beta), 0],
                     [0, 0, 1]])
    u0 = TABLE.universal_joint_m
    # eq. 4: the isocentre's displacement in the CRS: setup translation plus the UJ's motion.
    np.testing.assert_allclose(joints[:3], turn.T @ t + tilt_roll @ u0 - u0, atol=1e-15)
    assert joints[3] == pytest.approx(beta, abs=1e-15)
    # eq. 5-6: dL_n = |R a_nt - a_nb| - L_n.
    for n in range(2):
        top, bottom = TABLE.top_mounts_m[n], TABLE.bottom_mounts_m[n]
        expected = np.linalg.norm(tilt_roll @ top - bottom) - np.linalg.norm(top - bottom)
        assert joints[4 + n] == pytest.approx(expected, abs=1e-15)


def test_tilt_raises_the_gantry_end_and_lowers_the_foot_actuators() -> None:
    joints = TABLE.inverse(pose_from_correction([0.0, 0.0, 0.0], [0.0, 2.0 * DEG, 0.0]))
    assert joints[4] < 0.0 and joints[5] < 0.0  # actuators at the foot end (-Y) shorten
    assert joints[4] == pytest.approx(joints[5], abs=1e-15)
    rolled = TABLE.inverse(pose_from_correction([0.0, 0.0, 0.0], [0.0, 0.0, 2.0 * DEG]))
    assert rolled[4] == pytest.approx(-rolled[5], rel=1e-3)  # left and right move oppositely


@pytest.mark.parametrize(
    ('angles_deg', 'joint'),
    [([0.0, 5.5, 0.0], 'tilt'), ([0.0, -0.5, -6.0], 'roll'), ([100.0, 0.0, 0.0], 'turntable')],
)
def test_angles_beyond_the_device_range_are_refused(angles_deg: list[float], joint: str) -> None:
    with pytest.raises(JointLimitError, match=rf'{joint} = .* rad is outside its limit') as info:
        TABLE.inverse(pose_from_correction([0.0, 0.0, 0.0], np.radians(angles_deg)))
    assert info.value.joint == joint and info.value.unit == 'rad'


def test_pedestal_beyond_its_stroke_is_refused() -> None:
    with pytest.raises(JointLimitError, match=r'pedestal_z = 0.31 m is outside its limit 0.3 m'):
        TABLE.inverse(pose_from_correction([0.0, 0.0, 0.31], [0.0, 0.0, 0.0]))


def test_actuator_stroke_is_checked() -> None:
    limits = load_geometry(None, 'tilt_roll.yaml')[0]['limits']
    short = TABLE.with_overrides({'limits': {**limits, 'actuator_m': [-0.01, 0.01]}})
    with pytest.raises(JointLimitError, match='actuator_1 = -0.0'):
        short.inverse(pose_from_correction([0.0, 0.0, 0.0], [0.0, 4.0 * DEG, 0.0]))


def test_non_rigid_and_nan_poses_are_refused() -> None:
    with pytest.raises(InvalidPoseError, match='not a rotation'):
        TABLE.inverse(np.diag([1.0, 1.0, 1.1, 1.0]))
    with pytest.raises(InvalidPoseError, match='non-finite'):
        TABLE.inverse(np.full((4, 4), np.nan))
    with pytest.raises(InvalidPoseError, match=r'joint actuator_2 is nan m'):
        TABLE.forward([0.0, 0.0, 0.0, 0.0, 0.0, math.nan])


def test_unreachable_actuator_lengths_are_refused() -> None:
    with pytest.raises((ConvergenceError, WorkspaceError)):
        TABLE.forward([0.0, 0.0, 0.0, 0.0, 0.9, -0.9])


def test_forward_solves_the_length_equations() -> None:
    joints = TABLE.inverse(pose_from_correction([0.0, 0.0, 0.0], [0.0, 4.0 * DEG, -3.0 * DEG]))
    alpha, gamma = TABLE.tilt_roll_from_lengths(joints[4:6])
    assert alpha == pytest.approx(4.0 * DEG, abs=1e-14)
    assert gamma == pytest.approx(-3.0 * DEG, abs=1e-14)


def test_geometry_file_errors(tmp_path: Path) -> None:
    with pytest.raises(GeometryError, match='cannot read geometry file'):
        TiltRollTable(tmp_path / 'missing.yaml')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('universal_joint_m: [0, 0]\n')
    with pytest.raises(GeometryError, match=r"'universal_joint_m' must have shape \(3,\)"):
        TiltRollTable(bad)
    bad.write_text('[1, 2]\n')
    with pytest.raises(GeometryError, match='expected a mapping'):
        TiltRollTable(bad)
    bad.write_text('a: [\n')
    with pytest.raises(GeometryError, match='not valid YAML'):
        TiltRollTable(bad)
    with pytest.raises(GeometryError, match='cannot set tilt and roll independently'):
        TiltRollTable(overrides={'top_mounts_m': [[0.0, -0.6, 0.0], [0.0, -0.6, 0.0]],
                                 'bottom_mounts_m': [[0.0, -0.6, -0.4], [0.0, -0.6, -0.5]]})
    with pytest.raises(GeometryError, match='missing limits.tilt_deg'):
        TiltRollTable(overrides={'limits': {}})


def test_sensitivity_to_top_mount_errors() -> None:
    sensitivity = mount_sensitivity(TABLE)
    # The default geometry has longer lever arms than Litzenberg's table (±0.05° tilt and
    # ±0.2° roll for ±1 mm at 5°), so it is less sensitive; roll is the more sensitive one.
    assert 0.0 < sensitivity.tilt_error_rad < 0.05 * DEG
    assert sensitivity.tilt_error_rad < sensitivity.roll_error_rad < 0.2 * DEG


def test_mount_calibration_brings_angles_to_the_measurement_noise() -> None:
    rng = np.random.default_rng(5)
    true = TABLE.with_overrides({'top_mounts_m': TABLE.top_mounts_m + rng.uniform(-3e-3, 3e-3, (2, 3))})

    def changes_for(angles: np.ndarray) -> np.ndarray:
        return np.array([true.inverse(pose_from_correction([0, 0, 0], [0, a, g]))[4:6]
                         for a, g in angles])

    noise_rad = 0.005 * DEG
    train = rng.uniform(-5 * DEG, 5 * DEG, (30, 2))
    measured = train + rng.normal(0.0, noise_rad, train.shape)
    result = calibrate_top_mounts(TABLE, changes_for(train), measured)

    check = rng.uniform(-5 * DEG, 5 * DEG, (40, 2))
    lengths = changes_for(check)
    before = max(np.abs(np.subtract(TABLE.tilt_roll_from_lengths(c), a)).max()
                 for c, a in zip(lengths, check))
    after = max(np.abs(np.subtract(result.table.tilt_roll_from_lengths(c), a)).max()
                for c, a in zip(lengths, check))
    assert before > 0.05 * DEG
    assert after < 0.033 * DEG  # Litzenberg's calibrated maximum
    assert after < 4 * noise_rad
