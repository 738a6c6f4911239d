"""The errors of ``couch_controller``: one root, :class:`ControllerError`.

A refused value (a setting, a tumour measurement, a correction request) is also a
``ValueError``, as it was before this hierarchy, so that callers catching ``ValueError``
still catch it; a refused motion is not (nothing is wrong with the values asked for).
"""

from __future__ import annotations

from couch_interfaces.errors import ContractError
from couch_interfaces.quoting import bounded_args


class ControllerError(Exception):
    """The root of the controller's errors; its message is bounded
    (``couch_interfaces.quoting``)."""

    def __init__(self, *args: object) -> None:
        super().__init__(*bounded_args(args))


class SettingsError(ControllerError, ValueError):
    """A setting, or an argument of a core's constructor, that the controller refuses (a
    keep-out zone, speed or acceleration limits, tracking directions, a lag, a predictor,
    tumour limits, the executor's timeouts). The message names the value."""


class MeasurementError(ControllerError, ValueError):
    """A tumour position a predictor refuses (a non-finite one, or one not after the last)."""


class CorrectionRejected(ControllerError, ValueError):
    """A correction that will not be carried out; the message says why."""


class MotionRefused(ControllerError):
    """A motion the supervisor does not allow now; the message says why."""


class SetpointError(ControllerError, ContractError):
    """A joint assignment on ``couch_send_setpoint``'s command line that cannot be sent."""
