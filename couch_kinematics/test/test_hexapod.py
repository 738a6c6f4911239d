"""The Protura-type hexapod: closed-form IK, Newton FK, Jacobian, Table 1 ratios, refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from couch_kinematics import hexapod as hexapod_module
from couch_kinematics.errors import (
    ConvergenceError,
    GeometryError,
    InvalidPoseError,
    JointLimitError,
    WorkspaceError,
)
from couch_kinematics.hexapod import Hexapod
from couch_kinematics.hexapod_design import PAPER_SPEED_RATIOS, Layout, box_metrics, speed_ratios
from couch_kinematics.poses import pose_from_correction

from .conftest import assert_round_trip  # type: ignore[import-not-found]

HEXAPOD = Hexapod()


def test_round_trip_over_thousands_of_poses(random_poses) -> None:  # noqa: ANN001
    assert_round_trip(HEXAPOD, random_poses(3000, 0.05, 3.0, seed=2))


def test_zero_pose_is_home() -> None:
    np.testing.assert_allclose(HEXAPOD.inverse(np.eye(4)), 0.0, atol=1e-15)


def test_every_leg_keeps_its_length(random_poses) -> None:  # noqa: ANN001
    for pose in random_poses(50, 0.05, 3.0, seed=3):
        u = HEXAPOD.inverse(pose)
        legs = HEXAPOD.leg_vectors(pose, u)
        np.testing.assert_allclose(np.linalg.norm(legs, axis=1), HEXAPOD.leg_lengths_m, atol=1e-14)


def test_batch_equals_single_pose(random_poses) -> None:  # noqa: ANN001
    poses = random_poses(500, 0.05, 3.0, seed=4)
    batch = HEXAPOD.inverse_batch(np.stack(poses))
    single = np.array([HEXAPOD.inverse(p) for p in poses])
    np.testing.assert_allclose(batch, single, atol=1e-14)


def test_batch_refuses_naming_the_pose(random_poses) -> None:  # noqa: ANN001
    poses = np.stack(random_poses(10, 0.01, 1.0, seed=5))
    poses[7] = pose_from_correction([0.0, 0.3, 0.0], [0.0, 0.0, 0.0])
    with pytest.raises(JointLimitError, match=r'poses\[7\]: base_leg_'):
        HEXAPOD.inverse_batch(poses)
    poses[7, 2, 2] = math.nan
    with pytest.raises(InvalidPoseError, match=r'poses\[7\]'):
        HEXAPOD.inverse_batch(poses)


def test_jacobian_matches_finite_differences() -> None:
    pose = pose_from_correction([0.01, -0.02, 0.015], np.radians([1.0, -2.0, 1.5]))
    jac = HEXAPOD.jacobian(pose)
    step = 1e-7
    numeric = np.zeros((6, 6))
    for k in range(6):
        twist = np.zeros(6)
        twist[k] = step
        delta = pose_from_correction(twist[:3], [0.0, 0.0, 0.0])
        if k >= 3:
            from scipy.spatial.transform import Rotation

            delta[:3, :3] = Rotation.from_rotvec(twist[3:]).as_matrix()
            delta[:3, 3] = -delta[:3, :3] @ pose[:3, 3] + pose[:3, 3]  # rotate about t
        numeric[:, k] = (HEXAPOD.inverse(delta @ pose) - HEXAPOD.inverse(pose)) / step
    np.testing.assert_allclose(jac, numeric, atol=2e-6)


@pytest.mark.parametrize('direction', ['longitudinal', 'vertical', 'both'])
def test_table_1_speed_ratios_within_15_percent(direction: str) -> None:
    ratio = speed_ratios(HEXAPOD)[direction]
    assert ratio == pytest.approx(PAPER_SPEED_RATIOS[direction], rel=0.15)


def test_box_of_50_mm_and_3_degrees_has_no_singularity() -> None:
    metrics = box_metrics(HEXAPOD, samples=300)
    assert metrics['max_condition_number'] < 30.0
    assert metrics['min_leg_slide_cosine'] > 0.5
    assert metrics['max_slider_travel_m'] < HEXAPOD.joint_limits[0].high


def test_packaged_geometry_is_the_design() -> None:
    designed = Layout().geometry()
    for key, value in designed.items():
        np.testing.assert_allclose(getattr(HEXAPOD, key if key != 'slide_directions' else key),
                                   value, atol=1e-12)


def test_pure_translation_moves_legs_by_the_jacobian_columns() -> None:
    u = HEXAPOD.inverse(pose_from_correction([0.0, 1e-6, 0.0], [0.0, 0.0, 0.0]))
    np.testing.assert_allclose(u / 1e-6, HEXAPOD.jacobian(np.eye(4))[:, 1], atol=1e-5)


def test_slider_limit_is_refused_not_clipped() -> None:
    with pytest.raises(JointLimitError, match=r'base_leg_\d = .* m is outside its limit 0.25 m'):
        HEXAPOD.inverse(pose_from_correction([0.0, 0.3, 0.0], [0.0, 0.0, 0.0]))


def test_pose_with_no_real_root_is_refused() -> None:
    with pytest.raises(WorkspaceError, match='out of reach: leg base_leg_'):
        HEXAPOD.inverse(pose_from_correction([0.0, 0.0, 0.6], [0.0, 0.0, 0.0]))


def test_pose_near_a_singularity_is_refused() -> None:
    with pytest.raises(GeometryError, match='closer to perpendicular to its slide at home'):
        HEXAPOD.with_overrides({'min_leg_slide_cosine': 0.9})
    picky = HEXAPOD.with_overrides({'min_leg_slide_cosine': 0.6})
    with pytest.raises(WorkspaceError, match='too close to a singularity'):
        picky.inverse(pose_from_correction([0.0, 0.0, 0.08], [0.0, 0.0, 0.0]))


def test_forward_from_a_seed_and_its_iteration_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    pose = pose_from_correction([0.04, -0.03, 0.02], np.radians([2.0, -1.0, 2.5]))
    u = HEXAPOD.inverse(pose)
    np.testing.assert_allclose(HEXAPOD.forward(u, seed=pose), pose, atol=1e-12)
    monkeypatch.setattr(hexapod_module, 'FK_MAX_ITERATIONS', 1)
    with pytest.raises(ConvergenceError, match='did not converge in 1 iterations'):
        HEXAPOD.forward(u)


def test_bad_joints_are_refused() -> None:
    with pytest.raises(InvalidPoseError, match=r'expected shape \(6,\), got \(5,\)'):
        HEXAPOD.forward([0.0] * 5)
    with pytest.raises(InvalidPoseError, match='base_leg_3 is inf m'):
        HEXAPOD.forward([0.0, 0.0, math.inf, 0.0, 0.0, 0.0])


def test_slide_directions_must_be_unit() -> None:
    with pytest.raises(GeometryError, match='must be unit vectors'):
        Hexapod(overrides={'slide_directions': [[2.0, 0.0, 0.0]] * 6})
