"""Errors raised when a message or value breaks the contract: couch_interfaces' one root.

Every error is a ``ContractError`` (itself a ``ValueError``), so a node can refuse any bad
input with one ``except`` and still report the specific reason.
"""

from couch_interfaces.quoting import bounded_args


class ContractError(ValueError):
    """A value or message does not satisfy the couch interface contract. Its message is
    bounded (``couch_interfaces.quoting``): it never carries a huge input back whole."""

    def __init__(self, *args: object) -> None:
        super().__init__(*bounded_args(args))


class JointNameError(ContractError):
    """Unknown, missing or duplicated joint names."""


class ArrayLengthError(ContractError):
    """Arrays that must have the same length (or a fixed length) do not."""


class NonFiniteError(ContractError):
    """A NaN or infinite value where a finite number is required."""


class QuaternionNormError(ContractError):
    """A quaternion whose norm is further from 1 than the stated tolerance."""


class FrameIdError(ContractError):
    """A header or child frame id other than the one the topic requires."""


class StampError(ContractError):
    """A zero, stale or future time stamp."""


class DiagnosticLevelError(ContractError):
    """A diagnostic level byte that is not one of OK, WARN, ERROR, STALE."""


class UnknownModelError(ContractError):
    """A couch model name that the suite does not know."""


class NonRigidError(ContractError):
    """A matrix that is not a proper rigid transform (orthonormal rotation, det +1)."""


class ParameterError(ContractError):
    """A node parameter given on the command line or in a parameter file is unusable."""


class MissingParameterError(ParameterError):
    """A required node parameter was not given."""


class ParameterTypeError(ParameterError):
    """A node parameter was given with another type than the one it is declared with."""


class ParameterValueError(ParameterError):
    """A node parameter has a value outside what it allows (range, choices, finiteness)."""


class ExecutableNotFoundError(ContractError, FileNotFoundError):
    """A suite executable is neither beside the interpreter, on PATH, nor in the ament index."""
