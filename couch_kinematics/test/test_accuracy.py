"""Flanz's error model: E matrices, the lever-arm example, Table 3 sums, calibration."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from couch_kinematics.accuracy import (
    ErrorBudget,
    ErrorSource,
    SourceKind,
    corrected_joints,
    error_matrices,
    error_sums,
    identify_errors,
    pose_with_errors,
    workspace_grid,
)
from couch_kinematics.errors import GeometryError
from couch_kinematics.pps import SerialPPS

PPS = SerialPPS()
BUDGET = ErrorBudget.load()


def test_without_errors_the_chain_is_the_kinematics() -> None:
    q = workspace_grid(PPS)[::17]
    poses = pose_with_errors(PPS, q, np.zeros((6, 6)))
    for joints, pose in zip(q, poses):
        np.testing.assert_allclose(pose, PPS.forward(joints), atol=1e-14)


def test_lever_arm_example() -> None:
    # "a 1 mrad angular mounting error of the base plate can contribute (through the 2.5 m
    # lever arm) to a 2.5 mm vertical misplacement of the treatment point"
    errors = np.zeros((6, 6))
    errors[0, 3] = 1e-3  # frame 1 (base plate), rotation about X
    displacement = pose_with_errors(PPS, np.zeros((1, 6)), errors)[0, :3, 3]
    assert displacement[2] == pytest.approx(2.5e-3, rel=1e-3)


def test_error_matrix_is_translation_then_rotation() -> None:
    e = np.array([1e-3, -2e-3, 3e-3, 1e-4, 2e-4, -3e-4])
    m = error_matrices(e[None, None, :])[0, 0]
    np.testing.assert_allclose(m[:3, 3], e[:3])
    np.testing.assert_allclose(m[:3, :3], Rotation.from_rotvec(e[3:]).as_matrix())


def test_grid_has_the_papers_189_configurations() -> None:
    grid = workspace_grid(PPS)
    assert grid.shape == (189, 6)
    assert set(np.round(np.degrees(grid[:, 3]))) == {-90, -60, -30, 0, 30, 60, 90}


def test_table_3_sums_are_ordered_and_of_the_papers_size() -> None:
    sums = error_sums(PPS, BUDGET)
    assert sums.configurations == 189
    assert sums.absolute_sum_m >= sums.arithmetic_sum_m > sums.calibrated_rms_m
    assert sums.calibrated_rms_m > sums.repeatability_rms_m > 0.0
    # Paper: 10.11, 5.48, 0.38, 0.10 mm; the default budget gives the same order.
    for value, paper in zip(
        (sums.absolute_sum_m, sums.arithmetic_sum_m, sums.calibrated_rms_m, sums.repeatability_rms_m),
        (10.11e-3, 5.48e-3, 0.38e-3, 0.10e-3),
    ):
        assert paper / 2 < value < paper * 2


def test_arithmetic_sum_is_the_first_order_total() -> None:
    q = workspace_grid(PPS)[:20]
    total = pose_with_errors(PPS, q, BUDGET.generalized_errors(q))[:, :3, 3]
    nominal = pose_with_errors(PPS, q, np.zeros((6, 6)))[:, :3, 3]
    sums = error_sums(PPS, BUDGET, q)
    np.testing.assert_allclose(np.linalg.norm(total - nominal, axis=1),
                               sums.per_configuration['arithmetic_sum_m'], rtol=0.02)


def test_calibration_brings_the_error_down_to_the_measurement_noise() -> None:
    rng = np.random.default_rng(11)
    grid = workspace_grid(PPS)
    noise_m, noise_rad = 2e-5, 1e-5
    measured = pose_with_errors(PPS, grid, BUDGET.generalized_errors(grid))
    measured[:, :3, 3] += rng.normal(0.0, noise_m, (len(grid), 3))
    tilt = Rotation.from_rotvec(rng.normal(0.0, noise_rad, (len(grid), 3))).as_matrix()
    measured[:, :3, :3] = tilt @ measured[:, :3, :3]
    identified = identify_errors(PPS, grid, measured)
    assert identified.rms_residual_m < 2 * np.sqrt(3) * noise_m

    low = np.array([lim.low for lim in PPS.joint_limits]) * 0.9
    high = np.array([lim.high for lim in PPS.joint_limits]) * 0.9
    before, after = [], []
    for q in rng.uniform(low, high, (20, 6)):
        wanted = PPS.forward(q)
        plain = PPS.inverse(wanted)
        corrected = corrected_joints(PPS, identified, wanted)
        for joints, out in ((plain, before), (corrected, after)):
            reached = pose_with_errors(PPS, joints[None], BUDGET.generalized_errors(joints[None]))[0]
            out.append(np.linalg.norm(reached[:3, 3] - wanted[:3, 3]))
    assert max(before) > 1e-3  # millimetres without calibration
    assert max(after) < 3 * np.sqrt(3) * noise_m  # at the measurement noise after it


def test_bad_sources_are_refused(tmp_path) -> None:  # noqa: ANN001
    with pytest.raises(GeometryError, match='frame 7 is not in 1..6'):
        ErrorSource('x', 7, 'dx', (0.0,))
    with pytest.raises(GeometryError, match="component 'dq'"):
        ErrorSource('x', 1, 'dq', (0.0,))
    with pytest.raises(GeometryError, match='must be finite'):
        ErrorSource('x', 1, 'dx', (float('nan'),))
    bad = tmp_path / 'budget.yaml'
    bad.write_text('sources: [{name: a, frame: 1}]\nmeasurement_accuracy_m: 1\n')
    with pytest.raises(GeometryError, match='malformed error budget'):
        ErrorBudget.load(bad)


def test_random_sources_only_count_for_repeatability() -> None:
    budget = ErrorBudget(
        sources=(ErrorSource('backlash', 1, 'dx', (1e-4,), SourceKind.RANDOM),),
    )
    sums = error_sums(PPS, budget)
    assert sums.arithmetic_sum_m == 0.0
    assert sums.repeatability_rms_m == pytest.approx(1e-4)
