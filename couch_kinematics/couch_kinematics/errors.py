"""Errors of the kinematics core: one small hierarchy, every message names the value."""


class KinematicsError(ValueError):
    """A pose or joint vector that the couch cannot, or must not, reach."""


class InvalidPoseError(KinematicsError):
    """A NaN, infinite, wrongly shaped or non-rigid pose or joint vector."""


class JointLimitError(KinematicsError):
    """A joint (or a limited angle) outside its range; names joint, value, limit and unit."""

    def __init__(self, joint: str, value: float, low: float, high: float, unit: str) -> None:
        self.joint = joint
        self.value = value
        self.low = low
        self.high = high
        self.unit = unit
        limit = high if value > high else low
        msg = (
            f'{joint} = {value:.9g} {unit} is outside its limit {limit:.9g} {unit} '
            f'(range [{low:.9g}, {high:.9g}] {unit})'
        )
        super().__init__(msg)


class WorkspaceError(KinematicsError):
    """A pose with no real inverse-kinematics solution, or too close to a singularity."""


class ConvergenceError(KinematicsError):
    """An iterative solution (forward kinematics, calibration) that did not converge."""


class GeometryError(KinematicsError):
    """A geometry file or parameter set that is missing, malformed or inconsistent."""
