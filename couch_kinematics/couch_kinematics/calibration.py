"""Litzenberg's mount-position calibration of the tilt-and-roll table, and its sensitivity.

The actuator mounts must be known to the centre of rotation of their joints, which is hard
to measure. Litzenberg et al. instead adjust them in software "so that the calculated
angles agree with the measured angles" (to 0.033° at most), and give the sensitivity: ±1 mm
in the top mounts gives about ±0.05° of tilt and ±0.2° of roll at 5° corrections.

``calibrate_top_mounts`` fits the six top-mount coordinates to angles measured (e.g. with an
inclinometer) at known actuator changes; ``mount_sensitivity`` computes the sensitivity of a
geometry the way the paper states it.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from couch_kinematics.errors import ConvergenceError
from couch_kinematics.poses import pose_from_correction
from couch_kinematics.tilt_roll import TiltRollTable


@dataclass(frozen=True)
class MountCalibration:
    """Result of a top-mount fit.

    Attributes:
        table: the table with the fitted top mounts.
        top_mounts_m: (2, 3) fitted a_nt, m.
        max_residual_rad: largest |computed - measured| angle over the data, rad.
    """

    table: TiltRollTable
    top_mounts_m: np.ndarray
    max_residual_rad: float


def calibrate_top_mounts(
    nominal: TiltRollTable, actuator_changes_m: npt.ArrayLike, measured_angles_rad: npt.ArrayLike
) -> MountCalibration:
    """Fit the top mounts so that forward kinematics reproduces measured tilt and roll.

    Args:
        nominal: the table with its nominal (measured by hand) geometry, the fit's start.
        actuator_changes_m: (k, 2) actuator length changes applied, m.
        measured_angles_rad: (k, 2) tilt and roll measured at each, rad.

    Raises:
        ConvergenceError: the least-squares fit did not converge.
    """
    changes = np.asarray(actuator_changes_m, dtype=np.float64)
    measured = np.asarray(measured_angles_rad, dtype=np.float64)

    def table_with(x: np.ndarray) -> TiltRollTable:
        return nominal.with_overrides({'top_mounts_m': x.reshape(2, 3)})

    def residuals(x: np.ndarray) -> np.ndarray:
        table = table_with(x)
        computed = np.array([table.tilt_roll_from_lengths(dl) for dl in changes])
        return (computed - measured).ravel()

    start = nominal.top_mounts_m.ravel()
    result = least_squares(residuals, start, x_scale=1e-3, xtol=1e-14, ftol=1e-14, gtol=1e-14)
    if result.status <= 0:
        msg = f'mount calibration did not converge: {result.message}'
        raise ConvergenceError(msg)
    table = table_with(result.x)
    return MountCalibration(table, table.top_mounts_m, float(np.abs(result.fun).max()))


@dataclass(frozen=True)
class Sensitivity:
    """Worst angle errors from top-mount errors, rad, as Litzenberg states them."""

    tilt_error_rad: float
    roll_error_rad: float
    mount_error_m: float
    correction_rad: float


def mount_sensitivity(
    table: TiltRollTable, mount_error_m: float = 1e-3, correction_rad: float = math.radians(5.0)
) -> Sensitivity:
    """Tilt and roll errors when the true top mounts differ from the assumed ones.

    For an independent tilt correction and an independent roll correction of
    ``correction_rad``, the actuator changes are computed with the assumed mounts; the table
    whose top mounts are off by ±``mount_error_m`` in each coordinate (all 64 sign
    combinations) then reaches other angles. Returns the worst tilt error of the tilt case
    and the worst roll error of the roll case.
    """
    tilt_error = roll_error = 0.0
    cases = ((0, [0.0, correction_rad, 0.0]), (1, [0.0, 0.0, correction_rad]))
    for axis, angles in cases:
        changes = table.inverse(pose_from_correction([0.0, 0.0, 0.0], angles))[4:6]
        for signs in itertools.product((-1.0, 1.0), repeat=6):
            perturbed = table.top_mounts_m + mount_error_m * np.reshape(signs, (2, 3))
            true_table = table.with_overrides({'top_mounts_m': perturbed})
            reached = true_table.tilt_roll_from_lengths(changes)
            error = abs(reached[axis] - angles[axis + 1])
            if axis == 0:
                tilt_error = max(tilt_error, error)
            else:
                roll_error = max(roll_error, error)
    return Sensitivity(tilt_error, roll_error, mount_error_m, correction_rad)
