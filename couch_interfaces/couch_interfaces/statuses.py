"""The status protocol: status names, value keys, levels, results and states as enums.

The controller reports on ``/couch/correction_status`` and ``/diagnostics`` with
``diagnostic_msgs/DiagnosticStatus`` messages; their names, the keys of their values and the
values that clients match on (a correction's result, the motion state, the imaging system's
state) are the members below. The enums are ``StrEnum``: a member is the string on the wire
(``CorrectionResult.SETTLED == 'settled'``, and ``str``, ``format`` and f-strings give the
value), so a client may compare a received value with a member directly.

Clients match on these values, never on the free-text message: a request refused for the
couch's state says so in ``retry`` (``'true'``), not in its wording.

Plain Python, no ROS imports.
"""

from __future__ import annotations

import enum


class Level(enum.IntEnum):
    """``diagnostic_msgs/DiagnosticStatus`` levels."""

    OK = 0
    WARN = 1
    ERROR = 2
    STALE = 3


class StatusName(enum.StrEnum):
    """The names of the statuses the suite's nodes publish and others match on."""

    #: One per correction request and its outcome (``result``), on
    #: ``/couch/correction_status`` and ``/diagnostics``.
    CORRECTION = 'couch_controller/correction'
    #: The motion state: on a change with ``from``, ``to`` and ``reason``; once a second on
    #: ``/diagnostics`` with ``state``, ``reason`` and the controller's counters.
    MOTION = 'couch_controller/motion'
    #: The tumour-position gate's acceptances and refusals, once a second.
    TUMOUR_INPUT = 'couch_controller/tumour_input'
    #: The simulated imaging system (``couch_imaging``): its state and the residuals.
    IMAGING = 'couch_imaging'


class StatusKey(enum.StrEnum):
    """Keys of the controller's status values that clients match on."""

    RESULT = 'result'  # a CorrectionResult
    REASON = 'reason'  # why (a rejection, an abort, a transition)
    RETRY = 'retry'  # 'true': the request was sound, send it again later; 'false': do not
    REQUEST_STAMP_NS = 'request_stamp_ns'  # the request's stamp, ns, to match a status to it
    REPEATS_HELD_BACK = 'repeats_held_back'  # like rejections not reported since the last
    STATE = 'state'  # the MotionState when the status was published
    FROM = 'from'  # a transition's old MotionState
    TO = 'to'  # and its new one


class CorrectionResult(enum.StrEnum):
    """What became of a correction request (``result`` of a ``couch_controller/correction``
    status). Every request gets ``accepted`` or ``rejected``; an accepted one then ends
    ``settled``, ``not_settled`` or ``aborted``."""

    ACCEPTED = 'accepted'  # planned, moving: setpoints and the predicted move time
    REJECTED = 'rejected'  # refused, the couch holds: reason, retry
    SETTLED = 'settled'  # within tolerance: residual, move time
    NOT_SETTLED = 'not_settled'  # not within tolerance by the settle timeout
    ABORTED = 'aborted'  # cut short by a stop, an e-stop, a fault or the enable's release

    @property
    def final(self) -> bool:
        """Whether this result ends the request (nothing more is reported about it)."""
        return self is not CorrectionResult.ACCEPTED


#: The first answer to every request.
ANSWERS = (CorrectionResult.ACCEPTED, CorrectionResult.REJECTED)
#: What became of an accepted request.
OUTCOMES = (CorrectionResult.SETTLED, CorrectionResult.NOT_SETTLED, CorrectionResult.ABORTED)


class MotionState(enum.StrEnum):
    """The controller's motion state (``couch_controller.motion.Supervisor``)."""

    DISABLED = 'disabled'  # no enable held
    IDLE = 'idle'  # enabled, holding
    MOVING = 'moving'  # a correction
    TRACKING = 'tracking'  # following the tumour
    STOPPED = 'stopped'  # soft-stopped: release and press the enable again
    FAULT = 'fault'  # a watchdog tripped: reset once the cause is gone
    ESTOP = 'estop'  # latched until reset


class ImagingState(enum.StrEnum):
    """The simulated imaging system's state (``state`` of its ``couch_imaging`` status)."""

    WAITING = 'waiting'  # for couch state, the controller, motion enabled and idle
    CORRECTING = 'correcting'  # a correction was requested
    VERIFYING = 'verifying'  # the correction ended: image again once the couch rested
    VERIFIED = 'verified'  # the measured residual is within tolerance
    FAILED = 'failed'  # outside tolerance after the last attempt
