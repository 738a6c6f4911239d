"""Correction execution as a pure core: given the time and the couch's state, what to do.

The controller node converts and validates the messages it receives and hands them to a
:class:`CorrectionExecutor`; the executor decides and returns what the node must do, as a
list of actions in the order to carry them out: publish a setpoint, a tracking reference, a
tracking error or a status; call one of the drive's services; write a log line. It holds the
motion supervisor (:class:`~couch_controller.motion.Supervisor`) and everything between a
correction request and its result, as ``motion.Supervisor`` holds the motion states:

- A request stamped at or before the last one that began to execute is refused (a duplicate,
  or out of order). One that arrives while the drive takes the reset sent by the press of the
  enable waits for the reset's answer and starts with it (the actions of
  :meth:`CorrectionExecutor.drive_answered` hold its first setpoint), or is refused if the
  drive does not answer within :data:`DRIVE_TIMEOUT_S`; a second request is refused while
  one waits (retry), and does not replace it.
- An accepted request is planned (:class:`~couch_controller.correction.CorrectionPlanner`)
  and streamed: the goal at once and every :data:`GOAL_REPEAT_S`, or, through a keep-out
  buffer, the slower profile every tick. It has *settled* when the pose of the measured joints
  has been within tolerance for ``settle_hold_s`` (timed on the joints' stamps), *not
  settled* ``settle_timeout_s`` after the predicted end, and is *aborted* when the supervisor
  leaves ``moving`` (a stop, an e-stop, a fault, the enable released).
- The drive's stop, e-stop and reset are separate services: a stop or reset is sent once
  every earlier call is answered, an e-stop at once (dropping the stops and resets queued
  before it), and again when a reset is answered while the e-stop is latched. The drive's own
  reports (``drive_state``) are followed as :mod:`couch_controller.drive_reports` says.
- Tracking starts when fresh tumour positions arrive while motion is enabled and idle and the
  drive runs as commanded, and ends when they go stale. Enabled and idle takes a press of the
  enable: after a stop, an e-stop or a fault (the operator's, the drive's own as reported,
  the watchdogs', too many refused tumour positions) and its reset, neither tracking nor a
  correction moves the couch while the enable held since before it is refreshed; it must be
  released and pressed again (:class:`~couch_controller.motion.Supervisor`). So too after a
  lapse of the enable (not refreshed within its timeout: a lost link, a stopped client),
  however fresh the tumour positions: the trues that arrive after it are refused until a
  false.
- After a hold-up of the node (a tick more than half the state timeout after the last), the
  watchdogs judge the world as at the last punctual tick for one state timeout, and a waiting
  request waits for a punctual tick: the couch states and enables that arrived meanwhile are
  still on their way in (a held enable is not taken for lapsed).

Times are arguments (s, on the node's clock; stamps in ns); nothing here imports rclpy or
reads a clock, so every path runs in plain pytest (``couch_controller/test/test_executor.py``).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from couch_controller.correction import CorrectionPlan, CorrectionPlanner
from couch_controller.drive_reports import HEAR_S, DriveReport, DriveReports
from couch_controller.errors import CorrectionRejected, MotionRefused, SettingsError
from couch_controller.motion import DriveAction, MotionState, Supervisor
from couch_controller.plausibility import (
    PlausibilitySettings,
    PoseCrossCheck,
    StateCheck,
    Verdict,
)
from couch_controller.repeats import RepeatedRejections
from couch_controller.tracking import TrackingController
from couch_controller.tumour_input import Refusal, TumourGate
from couch_interfaces.checks import MAX_FUTURE_S
from couch_interfaces.names import DriveState, joint_names
from couch_interfaces.quoting import MAX_TEXT, quote
from couch_interfaces.statuses import CorrectionResult, Level, StatusKey, StatusName
from couch_kinematics.errors import KinematicsError
from couch_kinematics.poses import pose_residual

FloatArray = npt.NDArray[np.float64]

#: How long a drive call, and a request waiting for the drive's reset, wait for an answer, s.
DRIVE_TIMEOUT_S = 2.0
#: How often the goal of a correction is published again, s (a lost message is made good,
#: and a serial line is not filled with copies).
GOAL_REPEAT_S = 0.25

# ---------------------------------------------------------------- actions


@dataclass(frozen=True, eq=False)
class PublishSetpoint:
    """Publish joint positions on ``/couch/setpoint``, stamped when sent.

    Attributes:
        position: shape (n,), the model's joints in contract order, m or rad.
    """

    position: FloatArray


@dataclass(frozen=True, eq=False)
class PublishReference:
    """Publish a table-top pose reference on ``/couch/reference_pose``, stamped when sent.

    Attributes:
        table_top2room: shape (4, 4), m.
    """

    table_top2room: FloatArray


@dataclass(frozen=True, eq=False)
class PublishTrackingError:
    """Publish the tumour relative to the beam on ``/couch/tracking_error``.

    Attributes:
        error_m: shape (3,), m, in ``iec_fixed``.
        stamp_ns: the tumour position's stamp, ns.
    """

    error_m: FloatArray
    stamp_ns: int


@dataclass(frozen=True)
class PublishStatus:
    """Publish a status on ``/couch/correction_status`` and ``/diagnostics``."""

    level: Level
    name: StatusName
    message: str
    values: Mapping[str, str]


@dataclass(frozen=True)
class CallDrive:
    """Call the drive's ``/couch/drive/<action>`` service; hand its answer (or the lack of
    one) back with :meth:`CorrectionExecutor.drive_answered`, giving this record."""

    action: DriveAction
    call: int  # this call's number, counting from 1


class LogSeverity(enum.Enum):
    INFO = 'info'
    WARNING = 'warning'


@dataclass(frozen=True)
class Log:
    """Write a line to the node's log."""

    severity: LogSeverity
    text: str


Action = PublishSetpoint | PublishReference | PublishTrackingError | PublishStatus | CallDrive | Log


@dataclass(frozen=True)
class StateOutcome:
    """What became of a couch state: ``why`` it was ignored or refused (None: believed),
    and the actions to carry out (an encoder fault's stop and status)."""

    why: str | None
    actions: list[Action]


@dataclass(frozen=True)
class Reply:
    """The answer to an operator's service call and the actions to carry out before it."""

    success: bool
    message: str
    actions: list[Action]


# ---------------------------------------------------------------- settings


@dataclass(frozen=True)
class ExecutorSettings:
    """How corrections settle and how long the executor waits.

    The state timeout and the following-error limits are the supervisor's
    (:class:`~couch_controller.motion.SupervisorSettings`).
    """

    tolerance_m: float = 1e-4  # settled: table-top residual translation within, m
    tolerance_rad: float = math.radians(0.01)  # and residual rotation within, rad
    settle_hold_s: float = 0.1  # within tolerance for this long, s
    settle_timeout_s: float = 5.0  # not settled this long after the predicted end, s
    # The couch may follow the planned move this far behind the plan (its goal reached it
    # late) without a following error, s.
    following_lag_s: float = 0.5
    tracking_enabled: bool = True  # track when tumour positions arrive
    drive_timeout_s: float = DRIVE_TIMEOUT_S
    goal_repeat_s: float = GOAL_REPEAT_S
    # Couch states stamped further ahead of the node's clock are ignored, s.
    max_future_s: float = MAX_FUTURE_S
    # Which couch states are believed (couch_controller.plausibility).
    plausibility: PlausibilitySettings = PlausibilitySettings()

    def __post_init__(self) -> None:
        for name in ('tolerance_m', 'tolerance_rad', 'settle_hold_s', 'settle_timeout_s',
                     'following_lag_s', 'drive_timeout_s', 'goal_repeat_s', 'max_future_s'):
            value = getattr(self, name)
            positive = name not in ('following_lag_s', 'max_future_s')
            if not (math.isfinite(value) and (value > 0.0 if positive else value >= 0.0)):
                bound = '> 0' if positive else '>= 0'
                msg = f'executor setting {name} must be a finite number {bound}, got {value!r}'
                raise SettingsError(msg)


def _always(_action: DriveAction) -> bool:
    return True


@dataclass(frozen=True)
class _Request:
    correction: FloatArray  # (4, 4)
    stamp_ns: int


# ---------------------------------------------------------------- the executor


class CorrectionExecutor:
    """Executes corrections and tracking for the controller node; see the module docstring.

    Args:
        planner: plans corrections (it holds the kinematics and the keep-out zones).
        supervisor: the motion state machine; the executor is its only user.
        tracking: the tumour tracking core.
        gate: checks tumour positions and tracking references.
        settings: tolerances and timeouts.
        drive_available: whether the drive's service for an action can be called now (the
            node asks its service client); a call that cannot is not made, and a reset that
            cannot counts as refused.
    """

    def __init__(self, planner: CorrectionPlanner, supervisor: Supervisor,
                 tracking: TrackingController, gate: TumourGate,
                 settings: ExecutorSettings = ExecutorSettings(), *,
                 drive_available: Callable[[DriveAction], bool] = _always) -> None:
        self.planner, self.supervisor, self.tracking, self.gate = planner, supervisor, tracking, gate
        self.settings = settings
        self.kinematics = planner.kinematics
        self.joint_names = joint_names(self.kinematics.model)
        self.joint_units = tuple(self.kinematics.joint_units)
        self._drive_available = drive_available
        self._state_timeout_s = supervisor.settings.state_timeout_s
        self._following_limit: FloatArray = np.asarray(supervisor.settings.following_error,
                                                       dtype=float)
        self._out: list[Action] = []
        # The couch: its measured joints (and their stamp) as believed, when a joint state
        # last arrived (believed or not), its table-top pose as believed.
        self._joints: FloatArray | None = None
        self._joints_stamp_ns = 0
        self._joints_received_s: float | None = None
        self._pose: FloatArray | None = None
        # Which of them are believed: physically possible joints, a pose that agrees.
        limits = planner.speed_limit, planner.accel_limit
        self.states = StateCheck(self.joint_names, self.joint_units, *limits,
                                 settings.plausibility)
        self.poses = PoseCrossCheck(self.kinematics.forward, settings.plausibility)
        self._refusal_logged_s = -math.inf
        self._refusals_held = 0
        # The correction executing.
        self.plan: CorrectionPlan | None = None
        self._request_stamp_ns: int | None = None
        self._goal_sent_s: float | None = None
        self._settled_since_s: float | None = None
        # The stamp of the last request that began to execute: a request stamped at or
        # before it is a duplicate (repeated) or out of order, and is refused.
        self._executed_stamp_ns: int | None = None
        # A request waiting for the drive's reset (or a punctual tick), and since when.
        self._pending: tuple[_Request, float] | None = None
        # Where tracking moves about: the last settled target, or the last baseline.
        self.last_target: FloatArray | None = None
        self.last_reference: FloatArray | None = None
        # After a hold-up: until when the watchdogs still judge the world as at the last
        # punctual tick, and that tick's time.
        self._last_tick_s: float | None = None
        self._held_up_until_s = -math.inf
        self._punctual_tick_s = 0.0
        # Drive calls not answered yet (by call number: action, sent at) and waiting ones.
        self._in_flight: dict[int, tuple[DriveAction, float]] = {}
        self._queue: deque[DriveAction] = deque()
        self._calls = 0
        self._reset_sent_s = -math.inf  # when the last reset went to the drive
        # Which drive reports describe the drive after this node's resets.
        self.reports = DriveReports()
        self._kept: list[DriveReport] = []  # to follow once a reset is settled
        self.drive_state: str | None = None  # the state in the drive's last report
        self.accepted = 0
        self.rejected = 0
        self.repeats = RepeatedRejections()  # which rejections are reported: repeats.py

    # ------------------------------------------------------------ what the node reads

    @property
    def drive_ready(self) -> bool:
        """No reset of this node's is queued or on its way: the drive runs as commanded."""
        return not self.reports.resetting

    @property
    def waiting_stamp_ns(self) -> int | None:
        """The stamp of the request that waits for the drive's reset, if one does."""
        return None if self._pending is None else self._pending[0].stamp_ns

    @property
    def table_top2room(self) -> FloatArray | None:
        """The couch's last table-top pose, (4, 4)."""
        return self._pose

    def state_ok(self, now_s: float) -> bool:
        """Whether couch joint states arrive: the last within the state timeout of ``now_s``."""
        return (self._joints_received_s is not None
                and now_s - self._joints_received_s <= self._state_timeout_s)

    # ------------------------------------------------------------ the couch's state

    # The couch's state must be its newest: a state stamped long before the newest one (a
    # bag played back with its own stamps beside the running couch) or ahead of the node's
    # clock would be taken for where the couch is now, and a tracking baseline or a
    # correction planned from it. The stamps are compared with each other, not with the
    # clock: a simulated couch stamps its own time, which falls behind the clock when the
    # machine is too busy to step it in real time.

    def _old_state(self, stamp_ns: int, newest_ns: int | None, now_s: float) -> str | None:
        ahead_s = stamp_ns * 1e-9 - now_s
        if ahead_s > self.settings.max_future_s:
            return (f'stamped {ahead_s:.3f} s ahead of this node\'s clock; at most '
                    f'{self.settings.max_future_s:g} s is accepted')
        if newest_ns is not None:
            behind_s = (newest_ns - stamp_ns) * 1e-9
            if behind_s > self._state_timeout_s:
                return (f'stamped {behind_s:.3f} s before the newest couch state; at most '
                        f'{self._state_timeout_s:g} s is accepted')
        return None

    def joint_state(self, position: FloatArray, stamp_ns: int, now_s: float) -> StateOutcome:
        """Measured joints (shape (n,), m or rad, in contract order, checked by the node)
        stamped ``stamp_ns``, arrived at ``now_s``: believed if the couch could have reported
        them (:class:`~couch_controller.plausibility.StateCheck`), else refused; a run of
        refusals is an encoder fault (a soft stop, with the reason in the status)."""
        self._start()
        # Compared with the newest *believed* state: a refused one (a spoof stamped ahead of
        # the couch's clock) must not make the couch's own states look out of order.
        believed = self.states.last
        newest_ns = None if believed is None else believed[0]
        why = self._old_state(stamp_ns, newest_ns, now_s)
        if why is not None:
            return StateOutcome(why, self._take())
        self._joints_received_s = now_s
        if newest_ns is not None and stamp_ns <= newest_ns:
            return StateOutcome(None, self._take())  # out of order: the newer one stands
        q = np.asarray(position, dtype=float)
        verdict = self.states.offer(q, stamp_ns)
        if verdict.accepted:
            self._joints, self._joints_stamp_ns = q, stamp_ns
            self._pose_verdicts(self.poses.joints(stamp_ns, q), now_s)
        else:
            self._settled_since_s = None  # settling is timed on believed states only
            self._state_fault(verdict, 'implausible couch state', now_s)
        return StateOutcome(None if verdict.accepted else verdict.reason, self._take())

    def table_top_pose(self, table_top2room: FloatArray, stamp_ns: int,
                       now_s: float) -> StateOutcome:
        """The measured table-top pose (4, 4), stamped ``stamp_ns``, arrived at ``now_s``:
        believed once it agrees with the believed joints of its stamp
        (:class:`~couch_controller.plausibility.PoseCrossCheck`)."""
        self._start()
        believed = self.poses.believed
        newest_ns = None if believed is None else believed[0]
        why = self._old_state(stamp_ns, newest_ns, now_s)
        if why is not None:
            return StateOutcome(why, self._take())
        if newest_ns is not None and stamp_ns <= newest_ns:
            return StateOutcome(None, self._take())
        verdicts = self.poses.pose(stamp_ns, np.asarray(table_top2room, dtype=float))
        self._pose_verdicts(verdicts, now_s)
        refused = [v.reason for v in verdicts if not v.accepted]
        return StateOutcome(refused[-1] if refused else None, self._take())

    def _pose_verdicts(self, verdicts: list[Verdict], now_s: float) -> None:
        """The verdicts on the poses that paired: the newest agreeing one is believed; a
        refusal is logged, and a fault among them stops the couch."""
        if any(v.accepted for v in verdicts):
            believed = self.poses.believed
            assert believed is not None  # an accepted pose is believed
            self._pose = believed[1]
        refused = [v for v in verdicts if not v.accepted]
        if refused:
            faulted = [v for v in refused if v.fault is not None]
            self._state_fault((faulted or refused)[-1], 'table-top pose refused', now_s)

    def _state_fault(self, verdict: Verdict, what: str, now_s: float) -> None:
        """A refused couch state: logged (once a second at most, with the number held
        back: a glitching encoder at 100 Hz must not flood the log); an encoder fault it
        completes stops the couch."""
        if now_s - self._refusal_logged_s >= 1.0:
            held = self._refusals_held
            more = f' ({held} more refused since the last report)' if held else ''
            self._log(LogSeverity.WARNING, f'{what}: {verdict.reason}{more}')
            self._refusal_logged_s, self._refusals_held = now_s, 0
        else:
            self._refusals_held += 1
        if verdict.fault is None or self.supervisor.state is MotionState.FAULT:
            return
        self.supervisor.fault(now_s, f'encoder fault: {verdict.fault}')
        self._after_supervisor(now_s)

    @property
    def state_unconfirmed(self) -> str | None:
        """Why the couch's state is not confirmed for planning or settling, or None."""
        why = self.states.unconfirmed_reason()
        if why is None and self.poses.fault is not None:
            why = f'table-top pose fault: {self.poses.fault}'
        return why

    def _measured_at_s(self, now_s: float) -> float:
        """When the latest joint state was measured (its stamp), s.

        The stamp is the couch's own; it is kept within the last state timeout before
        ``now_s``, so a wrong or hostile stamp can neither postpone nor advance the checks
        by more than the state timeout allows anyway.
        """
        stamp_s = self._joints_stamp_ns * 1e-9
        return min(now_s, max(stamp_s, now_s - self._state_timeout_s))

    # ------------------------------------------------------------ output

    def _start(self) -> None:
        self._out = []

    def _take(self) -> list[Action]:
        out, self._out = self._out, []
        return out

    def _log(self, severity: LogSeverity, text: str) -> None:
        self._out.append(Log(severity, text))

    def _status(self, level: Level, message: str, values: Mapping[str, str],
                name: StatusName = StatusName.CORRECTION) -> None:
        values = dict(values)
        values.setdefault(StatusKey.STATE, self.supervisor.state.value)
        self._out.append(PublishStatus(level, name, message, values))

    def _reject(self, now_s: float, reason: str, stamp_ns: int | None,
                retry: bool = False) -> None:
        """Refuse a request. ``retry``: the request is sound, the couch could not take it
        now (motion not enabled, busy, one correction per press): send it again later."""
        self.rejected += 1
        reason = quote(reason, MAX_TEXT)  # a reason may quote the request (quoting.py)
        held = self.repeats.report(stamp_ns, reason, now_s)
        if held is None:
            return  # the same request refused for the same reason within a second: counted
        more = f' ({held} more like it since the last report)' if held else ''
        self._log(LogSeverity.WARNING, f'correction rejected: {reason}; the couch holds{more}')
        values: dict[str, str] = {
            StatusKey.RESULT: CorrectionResult.REJECTED.value, StatusKey.REASON: reason,
            StatusKey.RETRY: str(retry).lower(), StatusKey.REPEATS_HELD_BACK: str(held)}
        if stamp_ns is not None:
            values[StatusKey.REQUEST_STAMP_NS] = str(stamp_ns)
        self._status(Level.ERROR, f'rejected: {reason}{more}', values)

    def _flush_transitions(self) -> None:
        transitions = self.supervisor.transitions
        while transitions:
            t = transitions.popleft()
            level = Level.ERROR if t.new in (MotionState.FAULT, MotionState.ESTOP) else Level.OK
            text = f'{t.old.value} → {t.new.value}: {t.reason}'
            self._log(LogSeverity.INFO, f'motion {text}')
            self._status(level, text, {StatusKey.FROM: t.old.value, StatusKey.TO: t.new.value,
                                       StatusKey.REASON: t.reason}, name=StatusName.MOTION)

    # ------------------------------------------------------------ requests

    def invalid_request(self, reason: str, stamp_ns: int, now_s: float) -> list[Action]:
        """A request the node could not accept as a message (frame, finiteness, rigidity,
        stamp age): rejected, not to be sent again."""
        self._start()
        self._reject(now_s, f'invalid request: {reason}', stamp_ns)
        return self._take()

    def request(self, correction: FloatArray, stamp_ns: int, now_s: float) -> list[Action]:
        """A correction request (the motion (4, 4) to apply to the table top, in iec_fixed),
        stamped ``stamp_ns``, arrived at ``now_s``: started, made to wait for the drive's
        reset, or rejected."""
        self._start()
        request = _Request(np.asarray(correction, dtype=float), stamp_ns)
        executed = self._executed_stamp_ns
        if executed is not None and stamp_ns <= executed:
            self._reject(now_s, 'duplicate request: this stamp was executed already'
                         if stamp_ns == executed else 'request older than the last executed one',
                         stamp_ns)
        elif self._pending is not None and stamp_ns == self._pending[0].stamp_ns:
            # The same request again while it waits (a repeating sender): it will execute
            # once; a retry would only be refused again.
            self._reject(now_s, 'duplicate request: this stamp waits to execute already',
                         stamp_ns)
        elif self._pending is not None:
            self._reject(now_s, 'couch busy: another request waits for the drive', stamp_ns,
                         retry=True)
        elif not self.drive_ready or not self.state_ok(now_s) or self.state_unconfirmed:
            # The drive is answering the reset that enabling sent: plan when it has. Or the
            # couch state looks old: on a busy machine this request may be handled late, with
            # the fresh states still queued behind it; the next punctual tick decides. Or
            # the couch's state is not confirmed (an implausible one came lately): plan from
            # one confirmed, not from a glitch.
            self._pending = (request, now_s)
        else:
            self._start_correction(request, now_s)
        return self._take()

    def _start_correction(self, request: _Request, now_s: float) -> None:
        stamp_ns = request.stamp_ns
        sup = self.supervisor
        if not sup.may_move:
            self._reject(now_s, f'motion not allowed: couch {sup.state.value} ({sup.reason})',
                         stamp_ns, retry=True)
            return
        if sup.state is not MotionState.IDLE:
            self._reject(now_s, f'couch busy: {sup.state.value}', stamp_ns, retry=True)
            return
        if self._joints is None or self._pose is None or not self.state_ok(now_s):
            self._reject(now_s, 'no current couch state', stamp_ns, retry=True)
            return
        unconfirmed = self.state_unconfirmed
        if unconfirmed is not None:
            self._reject(now_s, unconfirmed, stamp_ns, retry=True)
            return
        try:
            # From the pose of the believed joints, which settling is judged on: the table
            # top's own (the hexapod's extension) differs from it only while moving.
            start_pose = self.kinematics.forward(self._joints)
        except KinematicsError as err:
            self._reject(now_s, f'the couch\'s joints have no pose: {err}', stamp_ns, retry=True)
            return
        try:
            plan = self.planner.plan(request.correction, start_pose, self._joints, now_s)
        except CorrectionRejected as err:
            self._reject(now_s, str(err), stamp_ns)
            return
        try:
            sup.begin(now_s, MotionState.MOVING)
        except MotionRefused as err:
            self._reject(now_s, str(err), stamp_ns, retry=True)
            return
        self._executed_stamp_ns = stamp_ns
        self.plan, self._settled_since_s, self._goal_sent_s = plan, None, None
        self._request_stamp_ns = stamp_ns
        self.accepted += 1
        values = {StatusKey.RESULT: CorrectionResult.ACCEPTED.value,
                  StatusKey.REQUEST_STAMP_NS: str(stamp_ns),
                  **plan.describe(self.joint_names, self.joint_units)}
        self._log(LogSeverity.INFO, f'correction accepted: predicted move {plan.predicted_s:.2f} s')
        self._status(Level.OK, f'accepted: predicted move time {plan.predicted_s:.3f} s', values)
        self._flush_transitions()
        self._stream_correction(now_s)  # the first setpoint now, not at the next tick

    def _serve_pending(self, now_s: float) -> None:
        if self._pending is None:
            return
        request, since_s = self._pending
        unconfirmed = self.state_unconfirmed
        waited_s = now_s - max(since_s, self._reset_sent_s)
        if self.drive_ready and (unconfirmed is None or not self.supervisor.may_move
                                 or self.states.fault is not None):
            self._pending = None
            self._start_correction(request, now_s)  # it says why if it cannot start
        elif waited_s > self.settings.drive_timeout_s:
            self._pending = None
            reason = (f'the drive did not answer its reset within '
                      f'{self.settings.drive_timeout_s:g} s' if not self.drive_ready else
                      f'no confirmed couch state within {self.settings.drive_timeout_s:g} s: '
                      f'{unconfirmed}')
            self._reject(now_s, reason, request.stamp_ns, retry=True)

    # ------------------------------------------------------------ the loop

    def tick(self, now_s: float) -> list[Action]:
        """The control tick at ``now_s``: watchdogs, the waiting request, the correction's
        setpoints and settling, tracking, the drive's calls."""
        self._start()
        self._follow_kept_reports(now_s)
        previous_s, self._last_tick_s = self._last_tick_s, now_s
        judged_at_s = now_s
        if (previous_s is not None and now_s - previous_s > self._state_timeout_s / 2
                and now_s >= self._held_up_until_s):
            # The node was held up (a busy machine): the states and enables that arrived
            # meanwhile are still on their way in, behind this tick in the node's queue or
            # still in the middleware's own threads, which were held up too (one tick, as
            # this was first, was not enough on a loaded machine, nor was 0.2 s). For one
            # state timeout the watchdogs judge the world as it was at the last punctual
            # tick; then they judge the present. A couch that went silent, or an enable
            # that really stopped, is caught that much later, never missed (a hold-up within
            # that time does not extend it: a machine that holds the node up again and
            # again does not keep the watchdogs in the past).
            self._held_up_until_s = now_s + self._state_timeout_s
            self._punctual_tick_s = previous_s
        if now_s < self._held_up_until_s:
            judged_at_s = self._punctual_tick_s
        age = None if self._joints_received_s is None else \
            max(0.0, judged_at_s - self._joints_received_s)
        following = None
        if self.plan is not None and self._joints is not None:
            # Compared at the time the couch measured its joints, not when they arrived: on a
            # busy machine the state can be a tick or more in flight, and the plan has moved
            # on meanwhile (a false following error of speed × delay). The couch may also
            # run up to following_lag_s behind the plan: the goal it follows reached it that
            # much later than the plan assumes.
            following = self.plan.move.following_error(
                self._measured_at_s(now_s), self._joints, lag_s=self.settings.following_lag_s,
                limit=self._following_limit)
        self.supervisor.tick(judged_at_s, age, following)
        self._abort_if_stopped()
        if judged_at_s == now_s:
            # Not on a tick after a hold-up: the couch state waiting behind it would look
            # old, and the request would be refused for it. The next tick serves it.
            self._serve_pending(now_s)
        if self.supervisor.state is MotionState.MOVING and self.plan is not None:
            self._stream_correction(now_s)
        self._track(now_s)
        self._run_drive_actions(now_s)
        self._flush_transitions()
        return self._take()

    def _abort_if_stopped(self) -> None:
        sup = self.supervisor
        if self.plan is not None and sup.state is not MotionState.MOVING:
            self._status(Level.ERROR, f'aborted: {sup.reason}',
                         {StatusKey.RESULT: CorrectionResult.ABORTED.value,
                          StatusKey.REASON: sup.reason,
                          StatusKey.REQUEST_STAMP_NS: str(self._request_stamp_ns)})
            self.plan = None
            # The couch stopped somewhere between the start and the target: the last
            # settled target is no longer where it stands, and tracking must not drive it
            # there. The next tracking starts from where the couch is.
            self.last_target = None

    def _stream_correction(self, now_s: float) -> None:
        """Command the correction; settled when the couch's own pose (forward kinematics of
        the measured joints) is within tolerance of the target for ``settle_hold_s``."""
        plan, joints, s = self.plan, self._joints, self.settings
        assert plan is not None and joints is not None  # a correction starts with both
        # Outside buffers the goal itself is the setpoint: the couch's own trajectory
        # generator moves time-optimally within the same limits (the plan is what the
        # following-error watchdog compares with). Through a buffer the executor streams
        # its slower profile, which the couch then follows exactly. The goal is repeated
        # every goal_repeat_s only; a streamed profile goes every tick.
        if plan.in_buffer or self._goal_sent_s is None or now_s - self._goal_sent_s >= s.goal_repeat_s:
            q = plan.move.position(now_s) if plan.in_buffer else plan.move.goal.copy()
            self._out.append(PublishSetpoint(q))
            self._goal_sent_s = now_s
        if not plan.move.done(now_s):
            return
        try:
            pose = self.kinematics.forward(joints)
        except KinematicsError:
            return
        translation, rotation = pose_residual(plan.target_pose, pose)
        if (translation <= s.tolerance_m and rotation <= s.tolerance_rad
                and self.state_unconfirmed is None):
            # Settling is timed on the couch's measurements, so the reported move time is
            # the couch's, not the node's tick and the state's transport on top of it.
            measured_s = self._measured_at_s(now_s)
            if self._settled_since_s is None:
                self._settled_since_s = measured_s
            if measured_s - self._settled_since_s >= s.settle_hold_s:
                self._finish(now_s, CorrectionResult.SETTLED, translation, rotation)
            return
        self._settled_since_s = None
        if now_s > plan.move.t0_s + plan.predicted_s + s.settle_timeout_s:
            self._finish(now_s, CorrectionResult.NOT_SETTLED, translation, rotation)

    def _finish(self, now_s: float, result: CorrectionResult, translation_m: float,
                rotation_rad: float) -> None:
        plan = self.plan
        assert plan is not None  # finishing the correction that streams
        end_s = now_s
        if result is CorrectionResult.SETTLED:
            assert self._settled_since_s is not None  # settled comes after settling
            end_s = self._settled_since_s
        took = end_s - plan.move.t0_s
        values = {StatusKey.RESULT: result.value,
                  StatusKey.REQUEST_STAMP_NS: str(self._request_stamp_ns),
                  'residual_mm': f'{translation_m * 1e3:.4f}',
                  'residual_deg': f'{math.degrees(rotation_rad):.5f}',
                  'move_time_s': f'{took:.3f}',
                  'predicted_move_time_s': f'{plan.predicted_s:.3f}'}
        if self._pose is not None:  # the measured table top (for the hexapod: the extension)
            top_m, top_rad = pose_residual(plan.target_pose, self._pose)
            values['table_top_residual_mm'] = f'{top_m * 1e3:.4f}'
            values['table_top_residual_deg'] = f'{math.degrees(top_rad):.5f}'
        self.last_target = plan.target_pose
        self.tracking.set_baseline(plan.target_pose)
        self.plan = None
        self.supervisor.end(now_s, MotionState.MOVING, f'correction {result.value}')
        text = (f'{result.value}: residual {translation_m * 1e3:.3f} mm, '
                f'{math.degrees(rotation_rad):.4f}° after {took:.2f} s '
                f'(predicted {plan.predicted_s:.2f} s)')
        self._log(LogSeverity.INFO, f'correction {text}')
        level = Level.OK if result is CorrectionResult.SETTLED else Level.ERROR
        self._status(level, text, values)

    # ------------------------------------------------------------ tracking

    def tumour_position(self, position_m: FloatArray, stamp_ns: int,
                        now_s: float) -> list[Action]:
        """A tumour displacement (3,), m, true at ``stamp_ns``: checked (stamp,
        plausibility) before it reaches the forecast; refusals are counted by the gate."""
        self._start()
        t_s = stamp_ns * 1e-9
        refusal = self.gate.check(t_s, position_m, now_s)
        if refusal is None:
            try:
                self.tracking.measurement(t_s, position_m)
            except ValueError as err:  # the predictor's own checks (a MeasurementError)
                refusal = self.gate.refuse(Refusal.MALFORMED, str(err))
        if refusal is not None:
            self._refuse_tumour(now_s, refusal)
        elif self._pose is not None:
            error = self.tracking.tracking_error_m(position_m, self._pose)
            self._out.append(PublishTrackingError(error, stamp_ns))
        return self._take()

    def tumour_malformed(self, reason: str, now_s: float) -> list[Action]:
        """A tumour position the node could not decode (frame, finiteness): refused."""
        self._start()
        self._refuse_tumour(now_s, self.gate.refuse(Refusal.MALFORMED, reason))
        return self._take()

    def _refuse_tumour(self, now_s: float, reason: str) -> None:
        """A refused tumour position or reference: the couch holds; after the gate's limit
        of refusals in a row, tracking soft-stops."""
        if self.gate.too_many and self.supervisor.state is MotionState.TRACKING:
            self.supervisor.stop(now_s, f'tracking stopped: {self.gate.consecutive} tumour '
                                        f'positions or references refused in a row ({reason})')
            self._run_drive_actions(now_s)
            self._flush_transitions()

    def _track(self, now_s: float) -> None:
        sup, trk, pose = self.supervisor, self.tracking, self._pose
        fresh = not trk.is_stale(now_s)
        if sup.state is MotionState.TRACKING and not fresh:
            last_s = trk.last_measurement_s
            age = (now_s - last_s) if last_s is not None else math.inf
            sup.end(now_s, MotionState.TRACKING,
                    f'tracking input stale ({age:.2f} s > {trk.stale_after_s:g} s): holding')
            return
        if (sup.state is MotionState.IDLE and fresh and self.settings.tracking_enabled
                and self.drive_ready and pose is not None and self.state_unconfirmed is None):
            baseline = self._tracking_baseline(pose)
            try:
                sup.begin(now_s, MotionState.TRACKING)
            except MotionRefused:
                return
            trk.set_baseline(baseline)
            # Tracking that stops and starts again (a release of the enable, a stop) goes on
            # about the same baseline: where the couch stands then is already shifted
            # against the tumour, and taken as the baseline it would be shifted once more.
            self.last_target = baseline
        if sup.state is not MotionState.TRACKING or pose is None:
            return
        reference = trk.reference(now_s)
        refusal = self.gate.check_offset(reference[:3, 3] - trk.baseline[:3, 3])
        if refusal is None:
            try:
                self.kinematics.inverse(reference)
            except KinematicsError as err:
                refusal = self.gate.refuse(Refusal.JOINT_LIMITS,
                                           f'tracking reference out of reach: {err}')
        if refusal is not None:
            self._refuse_tumour(now_s, refusal)  # the couch holds its last reference
            return
        zone, _ = self.planner.guard.check_pose(reference)
        if zone is not None:
            sup.fault(now_s, f'tracking reference enters keep-out zone {zone!r}')
            return
        trk.observe(now_s, reference, pose)
        self.last_reference = reference
        self._out.append(PublishReference(reference))

    def _tracking_baseline(self, pose: FloatArray) -> FloatArray:
        """What tracking moves about: the last settled correction's target, or the baseline
        of the last tracking, while the couch is still within the excursion limit of it,
        else where the couch is (it was moved since, or the last correction was aborted)."""
        target = self.last_target
        if target is not None:
            translation_m, _ = pose_residual(target, pose)
            if translation_m <= self.gate.limits.max_excursion_m:
                return target
        return pose

    # ------------------------------------------------------------ the operator

    def enable(self, on: bool, now_s: float) -> Reply:
        """The hold-to-run ``/couch/enable``: pressed (refreshed) or released."""
        self._start()
        success, message = self.supervisor.enable(now_s, on, self.state_ok(now_s))
        return self._after_operator(success, message, now_s)

    def stop(self, now_s: float) -> Reply:
        """``/couch/stop``: a soft stop; a correction under way is aborted."""
        self._start()
        success, message = self.supervisor.stop(now_s)
        return self._after_operator(success, message, now_s)

    def estop(self, now_s: float) -> Reply:
        """``/couch/estop``: the drive's e-stop goes at once, latched until reset."""
        self._start()
        success, message = self.supervisor.estop(now_s)
        return self._after_operator(success, message, now_s)

    def reset(self, now_s: float) -> Reply:
        """``/couch/reset``: leave an e-stop, fault or stop for ``disabled`` (motion needs a
        new press of the enable: one held since before the stop stays refused)."""
        self._start()
        faulted = self.supervisor.state is MotionState.FAULT
        success, message = self.supervisor.reset(now_s, self.state_ok(now_s))
        if success and faulted and (self.states.fault is not None or self.poses.fault is not None):
            # The operator acknowledged the encoder fault: the states are judged afresh from
            # the next one, confirmed over a window before anything is planned from them.
            self.states.reseed()
            self.poses.reseed()
            self._log(LogSeverity.INFO, 'encoder fault reset: couch states judged afresh')
        return self._after_operator(success, message, now_s)

    def arm_lost(self, reason: str, now_s: float) -> list[Action]:
        """A drive reports that this controller's arm of it lapsed (the arms did not reach
        it in time: a stall, a lost link): a soft stop with ``reason``; motion needs the
        enable released and pressed again, as after any stop."""
        self._start()
        self.supervisor.stop(now_s, reason)
        self._after_supervisor(now_s)
        return self._take()

    def _after_operator(self, success: bool, message: str, now_s: float) -> Reply:
        self._after_supervisor(now_s)
        return Reply(success, message, self._take())

    def _after_supervisor(self, now_s: float) -> None:
        self._abort_if_stopped()
        self._run_drive_actions(now_s)
        self._flush_transitions()

    # ------------------------------------------------------------ the drive

    def _run_drive_actions(self, now_s: float) -> None:
        """Pass the supervisor's drive actions on, in order, one at a time; an e-stop at once.

        The drive's stop, e-stop and reset are separate services, and calls to different
        services can overtake each other on the way. So a stop or reset waits until every
        earlier call is answered; an e-stop never waits, drops the stops and resets queued
        before it, and is sent again when a reset is answered while the e-stop is latched
        here (the drive may have taken that reset after the e-stop).
        """
        actions = self.supervisor.drive_actions
        while actions:
            action = actions.popleft()
            if action is DriveAction.ESTOP:
                for _ in range(self._queue.count(DriveAction.RESET)):  # never sent
                    self._kept.extend(self.reports.reset_dropped(now_s))
                self._queue.clear()
                self._call_drive(DriveAction.ESTOP, now_s)
            else:
                if action is DriveAction.RESET:
                    # Queued counts too: an enable pressed while this node's own stop is on
                    # its way queues a reset behind it, and the drive's report of that stop
                    # must not stop the couch again. Nor may a correction start before the
                    # drive has taken it (drive_ready).
                    self.reports.reset_queued(now_s)
                self._queue.append(action)
        self._send_queued(now_s)

    def _send_queued(self, now_s: float) -> None:
        timeout_s = self.settings.drive_timeout_s
        for call, (action, sent_s) in list(self._in_flight.items()):
            if now_s - sent_s > timeout_s:
                self._log(LogSeverity.WARNING,
                          f'drive {action.value} not answered within {timeout_s:g} s')
                del self._in_flight[call]
                if action is DriveAction.RESET:
                    self._reset_settled(False, now_s)
        while self._queue and not self._in_flight:
            if self._queue[0] is DriveAction.RESET and not self.reports.may_send_reset(now_s):
                return  # until the drive has reported once: see drive_reports
            self._call_drive(self._queue.popleft(), now_s)

    def _call_drive(self, action: DriveAction, now_s: float) -> None:
        if not self._drive_available(action):
            self._log(LogSeverity.WARNING, f'drive {action.value} service not available')
            if action is DriveAction.RESET:
                self._reset_settled(False, now_s)  # nothing to reset: the drive is not there yet
            return
        self._calls += 1
        self._in_flight[self._calls] = (action, now_s)
        if action is DriveAction.RESET:
            self._reset_sent_s = now_s
            reports = self.reports
            reports.reset_dispatched()
            if not reports.heard:
                self._log(LogSeverity.WARNING,
                          f'no drive report within {HEAR_S:g} s: reset sent without the '
                          'drive\'s reset count (its reports around this reset are not ordered)')
            elif now_s - reports.queued_s > 0.05:
                self._log(LogSeverity.INFO, f'reset sent after {now_s - reports.queued_s:.2f} s, '
                                            'when the drive first reported')
        self._out.append(CallDrive(action, self._calls))

    def drive_answered(self, call: CallDrive, taken: bool, now_s: float) -> list[Action]:
        """The drive answered ``call`` (``taken``: it succeeded), or the call ended without
        an answer (``taken`` False). A request that waited for this reset starts now."""
        self._start()
        awaited = self._in_flight.pop(call.call, None) is not None  # not given up on
        if call.action is DriveAction.RESET and awaited:
            self._reset_settled(taken, now_s)
        if call.action is not DriveAction.ESTOP and self.supervisor.state is MotionState.ESTOP:
            self._call_drive(DriveAction.ESTOP, now_s)  # the e-stop wins, whatever order the drive saw
        self._send_queued(now_s)
        self._follow_kept_reports(now_s)
        if (call.action is DriveAction.RESET and self._pending is not None and self.drive_ready
                and self.state_ok(now_s) and now_s >= self._held_up_until_s):
            # The request that waited for this reset starts now, not at the next tick (up
            # to a control period later). After a hold-up, or with the couch state looking
            # old, the next punctual tick decides, as in tick.
            self._serve_pending(now_s)
            self._flush_transitions()
        return self._take()

    def drive_reported(self, reports: Sequence[DriveReport], now_s: float) -> list[Action]:
        """The drive reports of one ``/diagnostics`` message (none: a message without one),
        arrived at ``now_s``: followed, or held back around this node's resets."""
        self._start()
        for report in reports:
            self.drive_state = report.state
            if self.reports.admit(report, now_s):
                self._follow_drive(report, now_s)
        if self._queue and not self._in_flight:
            self._send_queued(now_s)  # a reset that waited to hear from the drive
        return self._take()

    def _reset_settled(self, taken: bool, now_s: float) -> None:
        """This node's reset was answered (``taken`` by the drive or not), given up on or
        dropped. The reports held back meanwhile are followed next, from a call of its own
        (this may run deep inside the handling of a drive action)."""
        self._kept.extend(self.reports.reset_answered(taken, now_s))

    def _follow_kept_reports(self, now_s: float) -> None:
        """Follow the reports held back during a reset that was refused or not answered:
        they are the drive's present state."""
        while self._kept:
            self._follow_drive(self._kept.pop(0), now_s)

    def _follow_drive(self, report: DriveReport, now_s: float) -> None:
        """The drive e-stopped, stopped or faulted on its own (a button on the couch, a
        direct call of its services): the controller follows. A drive out of an e-stop that
        the controller holds is e-stopped again."""
        state, drive, sup = report.state, report.drive, self.supervisor
        if state == DriveState.ESTOP.value:
            if sup.state is not MotionState.ESTOP:
                sup.estop(now_s, f'the drive ({drive}) reports an e-stop')
                self._after_supervisor(now_s)
        elif sup.state is MotionState.ESTOP:
            if not self._in_flight:
                self._log(LogSeverity.WARNING, f'the drive ({drive}) is {state} while the e-stop '
                                               'is latched: e-stopping it again')
                self._call_drive(DriveAction.ESTOP, now_s)
        elif state == DriveState.FAULT.value and sup.may_move:
            sup.fault(now_s, f'the drive ({drive}) reports a fault')
            self._after_supervisor(now_s)
        elif state == DriveState.STOPPED.value and sup.may_move:
            sup.stop(now_s, f'the drive ({drive}) reports a stop')
            self._after_supervisor(now_s)
