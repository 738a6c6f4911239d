"""Errors of the simulated couch."""


class PlantError(ValueError):
    """A plant parameter, command or state that the plant refuses."""


class ParameterError(PlantError):
    """A missing, malformed or out-of-range plant parameter."""


class CommandError(PlantError):
    """A reference or setpoint that the plant refuses (non-finite, out of range, wrong size)."""


class PlantFault(PlantError):
    """The simulation left its valid range (kinematics diverged); the plant stops."""
