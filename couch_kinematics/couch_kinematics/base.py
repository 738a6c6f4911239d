"""What every couch model offers: joints, limits, inverse and forward kinematics."""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Self

import numpy as np
import numpy.typing as npt

from couch_kinematics.errors import InvalidPoseError, JointLimitError, KinematicsError
from couch_kinematics.poses import check_poses

#: Slack of limit checks for floating-point rounding, in the limit's unit (m or rad).
LIMIT_ROUNDING = 1e-12


@dataclass(frozen=True)
class Limit:
    """The closed range [low, high] of a joint or of a limited angle, in SI units, and the
    joint's speed and acceleration limits (like ros2_control's joint_limits), in ``unit``/s
    and ``unit``/s²; infinite for a limited angle that is not a joint."""

    name: str
    low: float
    high: float
    unit: str
    max_velocity: float = math.inf
    max_acceleration: float = math.inf

    def check(self, value: float) -> float:
        """Return ``value`` if it lies in the range.

        Raises:
            JointLimitError: naming the joint, the value, the limit and the unit.
        """
        # A value at the limit that only rounding moved past it is still at the limit.
        if not self.low - LIMIT_ROUNDING <= value <= self.high + LIMIT_ROUNDING:
            raise JointLimitError(self.name, value, self.low, self.high, self.unit)
        return value

    def as_dict(self) -> dict[str, Any]:
        """The limit for JSON output (motion limits only where the joint has them)."""
        out: dict[str, Any] = {'low': self.low, 'high': self.high, 'unit': self.unit}
        if math.isfinite(self.max_velocity):
            out['max_velocity'] = self.max_velocity
        if math.isfinite(self.max_acceleration):
            out['max_acceleration'] = self.max_acceleration
        return out


class CouchKinematics(abc.ABC):
    """Inverse and forward kinematics of one couch design.

    Poses are 4x4 ``table_top2room`` matrices (see ``couch_kinematics.poses``); joint
    vectors are (6,) arrays in ``joint_names`` order, in m or rad, zero at the home pose.
    """

    #: The model's name, as in couch_interfaces' ``CouchModel``.
    model: str
    #: Joint names, as in couch_interfaces' contract.
    joint_names: tuple[str, ...]
    #: Joint units, 'm' or 'rad', in ``joint_names`` order.
    joint_units: tuple[str, ...]
    #: One limit per joint, in ``joint_names`` order.
    joint_limits: tuple[Limit, ...]

    @abc.abstractmethod
    def __init__(self, geometry: str | Path | None = None,
                 overrides: dict[str, Any] | None = None, **kwargs: Any) -> None:
        """Read the geometry file (None: the packaged one of the model), with ``overrides``
        replacing some of its values (for calibration and tests)."""

    @abc.abstractmethod
    def inverse(self, table_top2room: npt.ArrayLike) -> np.ndarray:
        """Return the joints, shape (6,), that put the table top at ``table_top2room``.

        Raises:
            InvalidPoseError: a non-finite or non-rigid pose.
            JointLimitError: a joint or limited angle out of range (never clipped).
            WorkspaceError: a pose with no solution.
        """

    def inverse_batch(self, table_top2room: npt.ArrayLike) -> np.ndarray:
        """Return the joints for n poses (n, 4, 4) at once, shape (n, 6); refuses if any
        pose fails.

        One ``inverse`` per pose; a model with a vectorized solution overrides it.

        Raises:
            InvalidPoseError, JointLimitError, WorkspaceError: naming the first bad pose.
        """
        poses = check_poses(table_top2room)
        joints = np.empty((len(poses), len(self.joint_names)))
        for index, pose in enumerate(poses):
            try:
                joints[index] = self.inverse(pose)
            except KinematicsError as err:
                err.args = (f'poses[{index}]: {err}',)
                raise
        return joints

    @abc.abstractmethod
    def forward(self, joints: npt.ArrayLike) -> np.ndarray:
        """Return the 4x4 table-top pose for ``joints``, shape (6,).

        Raises:
            InvalidPoseError: a wrong shape or a non-finite joint value.
            WorkspaceError, ConvergenceError: no (converged) solution.
        """

    @abc.abstractmethod
    def geometry(self) -> dict[str, Any]:
        """The parameters in use, JSON-serializable, SI units."""

    def with_overrides(self, overrides: dict[str, Any]) -> Self:
        """The same model from the same geometry file, with some values replaced."""
        path, previous, kwargs = self._init_args
        return type(self)(path, {**previous, **overrides}, **kwargs)

    def _remember(self, path: str | Path | None, overrides: dict[str, Any] | None, **kwargs: Any) -> None:
        self._init_args = (path, dict(overrides or {}), kwargs)

    def check_joints(self, joints: npt.ArrayLike, *, limits: bool = True) -> np.ndarray:
        """Return ``joints`` as a finite (6,) float64 array, within limits if ``limits``.

        Raises:
            InvalidPoseError: a wrong shape or a non-finite value.
            JointLimitError: a joint outside its range.
        """
        q = np.asarray(joints, dtype=np.float64)
        if q.shape != (len(self.joint_names),):
            msg = f'{self.model} joints: expected shape ({len(self.joint_names)},), got {q.shape}'
            raise InvalidPoseError(msg)
        for name, unit, value in zip(self.joint_names, self.joint_units, q.tolist()):
            if not math.isfinite(value):
                msg = f'{self.model} joint {name} is {value!r} {unit}; a finite value is required'
                raise InvalidPoseError(msg)
        if limits:
            for limit, value in zip(self.joint_limits, q.tolist()):
                limit.check(value)
        return q

    @property
    def velocity_limits(self) -> np.ndarray:
        """Each joint's speed limit, (6,), in m/s or rad/s (``joint_units`` per s)."""
        return np.array([lim.max_velocity for lim in self.joint_limits])

    @property
    def acceleration_limits(self) -> np.ndarray:
        """Each joint's acceleration limit, (6,), in m/s² or rad/s²."""
        return np.array([lim.max_acceleration for lim in self.joint_limits])

    def joint_dict(self, joints: npt.ArrayLike) -> dict[str, float]:
        """Return ``{name: value}`` for a joint vector."""
        # + 0.0 turns -0.0 into 0.0 for people reading the output.
        return {n: v + 0.0 for n, v in zip(self.joint_names, np.asarray(joints, dtype=np.float64).tolist())}
