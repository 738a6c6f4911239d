"""The correction executor without ROS: every path from a request to its result.

A :class:`Room` plays the world around the executor: the couch (a PPS whose joints follow
the plan, stand still, or stop short), the operator's enable, the drive's answers and
reports, and the clock (10 ms ticks). Every test drives the executor through its public
calls and checks the actions it returns.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import overload

import numpy as np
import pytest

from couch_controller.correction import CorrectionPlanner
from couch_controller.drive_reports import HEAR_S, DriveReport
from couch_controller.errors import SettingsError
from couch_controller.executor import (
    DRIVE_TIMEOUT_S,
    GOAL_REPEAT_S,
    Action,
    CallDrive,
    CorrectionExecutor,
    ExecutorSettings,
    Log,
    LogSeverity,
    PublishReference,
    PublishSetpoint,
    PublishStatus,
    PublishTrackingError,
    StateOutcome,
)
from couch_controller.motion import (
    DriveAction,
    KeepOutZone,
    MotionState,
    Supervisor,
    SupervisorSettings,
    ZoneGuard,
)
from couch_controller.prediction import make_predictor
from couch_controller.tracking import TrackingController
from couch_controller.tumour_input import TumourGate, TumourLimits
from couch_interfaces.drive_resets import ResetCount
from couch_interfaces.statuses import CorrectionResult, Level, StatusKey, StatusName
from couch_kinematics.models import load_model
from couch_kinematics.poses import pose_from_correction, pose_residual

KIN = load_model('pps')
T0_S = 1000.0  # the node's clock at the start, s
TICK_S = 0.01
UP_2MM = pose_from_correction([0.0, 0.0, 0.002], [0.0, 0.0, 0.0])


def make_executor(zones: Sequence[KeepOutZone] = (),
                  settings: ExecutorSettings | None = None,
                  drive_available: Callable[[DriveAction], bool] = lambda _a: True,
                  ) -> CorrectionExecutor:
    """The controller node's executor with its default parameters, for the PPS."""
    following = tuple(0.01 if u == 'm' else 0.05 for u in KIN.joint_units)
    planner = CorrectionPlanner(KIN, KIN.velocity_limits, KIN.acceleration_limits,
                                ZoneGuard(zones), 0.1, math.radians(10.0))
    supervisor = Supervisor(SupervisorSettings(0.5, 0.5, following, estop_reset_hold_s=1.0))
    tracking = TrackingController(make_predictor('none'), ('longitudinal', 'vertical'),
                                  lag_s=0.2, estimate_lag=False, stale_after_s=0.5)
    return CorrectionExecutor(planner, supervisor, tracking, TumourGate(TumourLimits()),
                              settings or ExecutorSettings(), drive_available=drive_available)


class Room:
    """The executor's world: a couch, an operator holding the enable, a drive, a clock.

    ``couch``: ``'follow'`` (the joints are the plan's at each tick, plus ``offset``, which
    the couch comes to within its limits),
    ``'still'`` (they do not move) or ``'silent'`` (no state arrives any more).
    """

    def __init__(self, ex: CorrectionExecutor | None = None,
                 table_top: np.ndarray | None = None) -> None:
        self.ex = ex or make_executor()
        self.t = T0_S
        self.q = KIN.inverse(np.eye(4) if table_top is None else table_top)
        self.offset = np.zeros(6)
        self.applied = np.zeros(6)  # the offset as far as the couch has come to it
        self.couch = 'follow'
        self.holding = False
        self.pressed_s = -math.inf
        self.calls: list[CallDrive] = []  # drive calls not answered yet
        self.log: list[Action] = []  # every action, in order
        # The couch has reported for a while (its state is confirmed: plausibility.py).
        for k in range(10, 0, -1):
            self.t = T0_S - k * TICK_S
            self.feed()
        self.t = T0_S
        self.feed()

    @overload
    def take(self, actions: list[Action]) -> list[Action]: ...

    @overload
    def take(self, actions: StateOutcome) -> StateOutcome: ...

    def take(self, actions: list[Action] | StateOutcome) -> list[Action] | StateOutcome:
        if isinstance(actions, StateOutcome):
            self.take(actions.actions)
            return actions
        self.log.extend(actions)
        self.calls.extend(a for a in actions if isinstance(a, CallDrive))
        return actions

    def feed(self) -> None:
        """The couch's joints and pose arrive, stamped now."""
        stamp_ns = round(self.t * 1e9)
        joints = self.take(self.ex.joint_state(self.q, stamp_ns, self.t))
        pose = self.take(self.ex.table_top_pose(KIN.forward(self.q), stamp_ns, self.t))
        assert joints.why is None and pose.why is None, (joints.why, pose.why)

    def drive_report(self, state: str = 'running', count: int = 0) -> list[Action]:
        report = DriveReport('couch_plant', state, ResetCount('run-a', count))
        return self.take(self.ex.drive_reported([report], self.t))

    def press(self) -> list[Action]:
        """Press the enable (and hold it from now on)."""
        self.holding, self.pressed_s = True, self.t
        reply = self.ex.enable(True, self.t)
        assert reply.success, reply.message
        return self.take(reply.actions)

    def answer(self, action: DriveAction, taken: bool = True) -> list[Action]:
        """The drive answers the oldest unanswered call of ``action``."""
        call = next(c for c in self.calls if c.action is action)
        self.calls.remove(call)
        return self.take(self.ex.drive_answered(call, taken, self.t))

    def ready(self) -> None:
        """The drive has reported, the enable is pressed and the drive's reset answered."""
        self.drive_report()
        self.press()
        self.answer(DriveAction.RESET)
        assert self.ex.drive_ready and self.ex.supervisor.state is MotionState.IDLE

    def request(self, correction: np.ndarray = UP_2MM, stamp_ns: int | None = None) -> list[Action]:
        stamp_ns = round(self.t * 1e9) if stamp_ns is None else stamp_ns
        return self.take(self.ex.request(correction, stamp_ns, self.t))

    def step(self, dt_s: float = TICK_S) -> list[Action]:
        """``dt_s`` passes; the couch moves and reports, the enable is refreshed; a tick."""
        self.t += dt_s
        actions: list[Action] = []
        plan = self.ex.plan
        if self.couch == 'follow' and plan is not None:
            # The offset comes on as a couch would come to it: at 2 mm/s (mrad/s) at most.
            self.applied += np.clip(self.offset - self.applied, -0.002 * dt_s, 0.002 * dt_s)
            self.q = plan.move.position(self.t) + self.applied
        if self.couch != 'silent':
            self.feed()
        if self.holding and self.t - self.pressed_s >= 0.15:
            self.pressed_s = self.t
            actions += self.ex.enable(True, self.t).actions
        actions += self.ex.tick(self.t)
        return self.take(actions)

    def run(self, seconds: float, until: Callable[[list[Action]], bool] | None = None) -> list[Action]:
        """Ticks for ``seconds`` (or until ``until(actions of a tick)``); all their actions."""
        out: list[Action] = []
        end_s = self.t + seconds
        while self.t < end_s - 1e-9:
            actions = self.step()
            out += actions
            if until is not None and until(actions):
                break
        return out


def statuses(actions: Sequence[Action], name: StatusName = StatusName.CORRECTION) -> list[PublishStatus]:
    return [a for a in actions if isinstance(a, PublishStatus) and a.name == name]


def results(actions: Sequence[Action]) -> list[str]:
    return [s.values[StatusKey.RESULT] for s in statuses(actions)]


def result(actions: Sequence[Action], wanted: CorrectionResult) -> PublishStatus:
    found = [s for s in statuses(actions) if s.values.get(StatusKey.RESULT) == wanted]
    assert len(found) == 1, [s.message for s in statuses(actions)]
    return found[0]


def setpoints(actions: Sequence[Action]) -> list[np.ndarray]:
    return [a.position for a in actions if isinstance(a, PublishSetpoint)]


def drive_calls(actions: Sequence[Action]) -> list[DriveAction]:
    return [a.action for a in actions if isinstance(a, CallDrive)]


def transitions(actions: Sequence[Action]) -> list[tuple[str, str]]:
    return [(s.values[StatusKey.FROM], s.values[StatusKey.TO])
            for s in statuses(actions, StatusName.MOTION)]


def warnings(actions: Sequence[Action]) -> list[str]:
    return [a.text for a in actions if isinstance(a, Log) and a.severity is LogSeverity.WARNING]


def settled(actions: list[Action]) -> bool:
    return CorrectionResult.SETTLED in results(actions)


# ---------------------------------------------------------------- the way it should go


def test_a_request_is_planned_streamed_and_settles() -> None:
    room = Room()
    room.ready()
    stamp_ns = round(room.t * 1e9)
    actions = room.request(UP_2MM, stamp_ns)
    accepted = result(actions, CorrectionResult.ACCEPTED)
    assert accepted.level is Level.OK
    assert accepted.values[StatusKey.REQUEST_STAMP_NS] == str(stamp_ns)
    assert accepted.values[StatusKey.STATE] == MotionState.MOVING
    assert float(accepted.values['setpoint.vertical_m']) == pytest.approx(0.002, abs=1e-9)
    assert transitions(actions) == [('idle', 'moving')]
    # The first setpoint, the goal, with the answer: not at the next tick.
    (goal,) = setpoints(actions)
    assert goal == pytest.approx(KIN.inverse(UP_2MM))
    assert actions.index(accepted) < actions.index(next(a for a in actions
                                                        if isinstance(a, PublishSetpoint)))
    plan = room.ex.plan
    assert plan is not None and not plan.in_buffer
    # The goal again every GOAL_REPEAT_S, not every tick.
    during = room.run(1.0, until=settled)
    sent = setpoints(during)
    assert 1 <= len(sent) <= math.ceil(1.0 / GOAL_REPEAT_S)
    assert all(q == pytest.approx(goal) for q in sent)
    done = result(during, CorrectionResult.SETTLED)
    assert done.level is Level.OK and done.values[StatusKey.REQUEST_STAMP_NS] == str(stamp_ns)
    # Settled once within tolerance for settle_hold_s (0.1 s), not when first within.
    arrived_s = plan.move.t0_s + plan.predicted_s
    assert arrived_s + 0.1 - TICK_S <= room.t <= arrived_s + 0.1 + 2 * TICK_S
    assert float(done.values['residual_mm']) < 1e-6
    # Timed on the joints' stamps: the move, then settle_hold_s within tolerance.
    assert float(done.values['move_time_s']) == pytest.approx(plan.predicted_s, abs=0.02)
    assert 'table_top_residual_mm' in done.values
    assert room.ex.supervisor.state is MotionState.IDLE and room.ex.plan is None
    assert room.ex.last_target is not None
    assert pose_residual(room.ex.last_target, UP_2MM)[0] < 1e-12
    assert room.ex.tracking.baseline == pytest.approx(UP_2MM)  # tracking moves about it
    assert not setpoints(room.run(0.5))  # nothing more once settled
    assert room.ex.accepted == 1 and room.ex.rejected == 0


def test_through_a_keep_out_buffer_the_slower_profile_streams_every_tick() -> None:
    # A box under the table top (its surface 0.15 m below the isocentre): the table top is
    # 50 mm above it, within its 100 mm buffer, and does not enter it moving up 2 mm.
    floor = KeepOutZone('floor', np.array([-2.0, -3.0, -1.0]), np.array([2.0, 3.0, -0.2]), 0.1)
    room = Room(make_executor([floor]))
    room.ready()
    room.request()
    plan = room.ex.plan
    assert plan is not None and plan.in_buffer
    during = room.run(plan.predicted_s - 0.05)
    sent = setpoints(during)
    assert len(sent) == len([a for a in during if isinstance(a, PublishSetpoint)]) >= 0.9 * (
        (plan.predicted_s - 0.05) / TICK_S)
    vertical = [q[2] for q in sent]
    assert vertical == sorted(vertical) and vertical[-1] < 0.002  # the profile, not the goal


def test_one_correction_per_press_of_the_enable() -> None:
    room = Room()
    room.ready()
    room.request()
    assert settled(room.run(2.0, until=settled))
    again = result(room.request(pose_from_correction([0.0, 0.0, -0.002], [0, 0, 0])),
                   CorrectionResult.REJECTED)
    assert 'one correction per press of the enable' in again.values[StatusKey.REASON]
    assert again.values[StatusKey.RETRY] == 'true'


# ---------------------------------------------------------------- settling fails


def test_a_couch_that_stops_short_is_not_settled_after_the_timeout() -> None:
    room = Room(make_executor(settings=ExecutorSettings(settle_timeout_s=0.5)))
    room.offset[2] = -0.001  # 1 mm short: outside the 0.1 mm tolerance, within following
    room.ready()
    room.request()
    plan = room.ex.plan
    assert plan is not None
    deadline_s = plan.move.t0_s + plan.predicted_s + 0.5
    before = room.run(deadline_s - room.t - 0.02)
    assert not [r for r in results(before) if r != CorrectionResult.ACCEPTED]
    after = room.run(0.1)
    failed = result(after, CorrectionResult.NOT_SETTLED)
    assert failed.level is Level.ERROR
    assert float(failed.values['residual_mm']) == pytest.approx(1.0, abs=1e-3)
    assert failed.message.startswith('not_settled: residual 1.000 mm')
    assert room.ex.plan is None and room.ex.supervisor.state is MotionState.IDLE
    assert transitions(after) == [('moving', 'idle')]
    assert not setpoints(room.run(0.5))


def test_a_couch_that_does_not_follow_faults_and_the_correction_is_aborted() -> None:
    room = Room()
    room.couch = 'still'
    room.ready()
    room.request(pose_from_correction([0.0, 0.05, 0.0], [0, 0, 0]))  # 50 mm: about 1.5 s
    actions = room.run(3.0, until=lambda a: bool(results(a)))
    aborted = result(actions, CorrectionResult.ABORTED)
    assert 'following error of joint 2' in aborted.values[StatusKey.REASON]
    assert room.ex.supervisor.state is MotionState.FAULT
    assert drive_calls(actions) == [DriveAction.STOP]
    assert room.ex.last_target is None  # tracking must not drive the couch there


# ---------------------------------------------------------------- the drive's reset


def test_a_request_during_the_drive_reset_waits_and_starts_with_its_answer() -> None:
    room = Room()
    room.drive_report()
    assert drive_calls(room.press()) == [DriveAction.RESET]
    assert not room.ex.drive_ready
    stamp_ns = round(room.t * 1e9)
    assert room.request(UP_2MM, stamp_ns) == []  # waits, nothing said yet
    assert room.ex.waiting_stamp_ns == stamp_ns
    room.t += 0.003
    answer = room.answer(DriveAction.RESET)
    # Planned and started in the answer, not at the next tick.
    assert result(answer, CorrectionResult.ACCEPTED).values[StatusKey.REQUEST_STAMP_NS] == str(stamp_ns)
    assert len(setpoints(answer)) == 1 and transitions(answer) == [('idle', 'moving')]
    assert room.ex.waiting_stamp_ns is None


def test_a_request_waits_at_most_the_drive_timeout_for_the_reset() -> None:
    room = Room()
    room.drive_report()
    room.press()
    stamp_ns = round(room.t * 1e9)
    room.request(UP_2MM, stamp_ns)
    still_waiting = room.run(DRIVE_TIMEOUT_S - 0.05)
    assert results(still_waiting) == [] and room.ex.waiting_stamp_ns == stamp_ns
    late = room.run(0.1)
    refused = result(late, CorrectionResult.REJECTED)
    assert refused.values[StatusKey.REASON] == 'the drive did not answer its reset within 2 s'
    assert refused.values[StatusKey.RETRY] == 'true'
    assert refused.values[StatusKey.REQUEST_STAMP_NS] == str(stamp_ns)
    assert 'drive reset not answered within 2 s' in warnings(late)
    assert room.ex.drive_ready and room.ex.waiting_stamp_ns is None  # given up on
    assert not setpoints(late)
    # Its answer, if it comes after all, starts nothing.
    assert results(room.answer(DriveAction.RESET)) == []
    assert room.ex.plan is None


def test_another_request_is_refused_while_one_waits_and_the_first_is_served() -> None:
    room = Room()
    room.drive_report()
    room.press()
    first_ns = round(room.t * 1e9)
    room.request(UP_2MM, first_ns)
    second = room.request(pose_from_correction([0.0, 0.0, -0.002], [0, 0, 0]), first_ns + 1000)
    refused = result(second, CorrectionResult.REJECTED)
    assert refused.values[StatusKey.REASON] == 'couch busy: another request waits for the drive'
    assert refused.values[StatusKey.RETRY] == 'true'
    assert refused.values[StatusKey.REQUEST_STAMP_NS] == str(first_ns + 1000)
    assert room.ex.waiting_stamp_ns == first_ns  # the newer one does not replace it
    answer = room.answer(DriveAction.RESET)
    assert result(answer, CorrectionResult.ACCEPTED).values[StatusKey.REQUEST_STAMP_NS] == str(first_ns)
    (goal,) = setpoints(answer)
    assert goal == pytest.approx(KIN.inverse(UP_2MM))


def test_the_waiting_request_sent_again_is_a_duplicate_and_executes_once() -> None:
    # A sender that repeats its request (at 200 Hz, a probe found) while it waits for the
    # drive's reset: each copy is refused as a duplicate, not as busy with a retry.
    room = Room()
    room.drive_report()
    room.press()
    stamp_ns = round(room.t * 1e9)
    room.request(UP_2MM, stamp_ns)
    again = result(room.request(UP_2MM, stamp_ns), CorrectionResult.REJECTED)
    assert again.values[StatusKey.REASON] == 'duplicate request: this stamp waits to execute already'
    assert StatusKey.RETRY not in again.values or again.values[StatusKey.RETRY] == 'false'
    assert room.ex.waiting_stamp_ns == stamp_ns
    answer = room.answer(DriveAction.RESET)
    assert result(answer, CorrectionResult.ACCEPTED).values[StatusKey.REQUEST_STAMP_NS] == str(stamp_ns)
    after = result(room.request(UP_2MM, stamp_ns), CorrectionResult.REJECTED)
    assert after.values[StatusKey.REASON] == 'duplicate request: this stamp was executed already'


def test_a_reset_the_drive_refuses_still_lets_the_waiting_request_start() -> None:
    # Refused or taken, the reset is over: the drive runs as it ran, and the request goes.
    room = Room()
    room.drive_report()
    room.press()
    room.request()
    answer = room.answer(DriveAction.RESET, taken=False)
    assert CorrectionResult.ACCEPTED in results(answer)


def test_a_reset_waits_until_the_drive_has_reported_once() -> None:
    room = Room()
    assert drive_calls(room.press()) == []  # no drive report yet: no count to mark it
    assert drive_calls(room.run(HEAR_S - 0.05)) == []
    late = room.run(0.1)
    assert drive_calls(late) == [DriveAction.RESET]
    assert any('no drive report within 1.5 s' in w for w in warnings(late))


def test_a_reset_goes_as_soon_as_the_drive_reports() -> None:
    room = Room()
    room.press()
    room.run(0.2)
    assert drive_calls(room.drive_report()) == [DriveAction.RESET]


def test_a_missing_drive_service_counts_as_a_refused_reset() -> None:
    room = Room(make_executor(drive_available=lambda action: action is not DriveAction.RESET))
    room.drive_report()
    actions = room.press()
    assert drive_calls(actions) == [] and 'drive reset service not available' in warnings(actions)
    assert room.ex.drive_ready
    assert CorrectionResult.ACCEPTED in results(room.request())


def test_a_second_stop_or_reset_waits_for_the_answer_to_the_first() -> None:
    room = Room()
    room.drive_report()
    assert drive_calls(room.press()) == [DriveAction.RESET]
    release = room.ex.enable(False, room.t)
    again = room.ex.enable(True, room.t)
    assert drive_calls(room.take(release.actions + again.actions)) == []  # behind the reset
    assert drive_calls(room.answer(DriveAction.RESET)) == [DriveAction.STOP]
    assert drive_calls(room.answer(DriveAction.STOP)) == [DriveAction.RESET]
    assert not room.ex.drive_ready
    room.answer(DriveAction.RESET)
    assert room.ex.drive_ready


# ---------------------------------------------------------------- stops and e-stops


def start_a_long_move(room: Room) -> None:
    room.ready()
    room.request(pose_from_correction([0.0, 0.05, 0.0], [0, 0, 0]))  # about 1.5 s
    room.run(0.3)
    assert room.ex.supervisor.state is MotionState.MOVING and setpoints(room.log)


def test_an_estop_while_streaming_aborts_and_no_setpoint_follows() -> None:
    room = Room()
    start_a_long_move(room)
    reply = room.ex.estop(room.t)
    assert reply.success
    actions = room.take(reply.actions)
    aborted = result(actions, CorrectionResult.ABORTED)
    assert aborted.level is Level.ERROR and aborted.values[StatusKey.REASON] == 'e-stop requested'
    assert drive_calls(actions) == [DriveAction.ESTOP]
    assert transitions(actions) == [('moving', 'estop')]
    assert room.ex.plan is None and room.ex.last_target is None
    after = room.run(1.0)
    assert not setpoints(after) and not results(after)
    refused = result(room.request(UP_2MM), CorrectionResult.REJECTED)
    assert refused.values[StatusKey.REASON].startswith('motion not allowed: couch estop')


def test_a_stop_while_streaming_aborts_and_holds() -> None:
    room = Room()
    start_a_long_move(room)
    actions = room.take(room.ex.stop(room.t).actions)
    assert result(actions, CorrectionResult.ABORTED).values[StatusKey.REASON] == 'stop requested'
    assert drive_calls(actions) == [DriveAction.STOP]
    assert room.ex.supervisor.state is MotionState.STOPPED
    assert not setpoints(room.run(1.0))
    refused = result(room.request(UP_2MM), CorrectionResult.REJECTED)
    assert refused.values[StatusKey.REASON].startswith('motion not allowed: couch stopped')
    assert refused.values[StatusKey.RETRY] == 'true'


def test_a_released_enable_aborts_the_correction() -> None:
    room = Room()
    start_a_long_move(room)
    room.holding = False  # not refreshed: the hold-to-run switch let go
    actions = room.run(1.0, until=lambda a: bool(results(a)))
    assert 'enable not refreshed' in result(actions, CorrectionResult.ABORTED).values[StatusKey.REASON]
    assert drive_calls(actions) == [DriveAction.STOP]


def test_a_release_and_a_new_press_mid_move_stop_and_reset_the_drive_and_command_nothing() -> None:
    """What the drive's braking relies on (issue 30): from the release of the enable mid-move
    to the next correction no setpoint goes out (one where the couch stands would be a new
    target, overshot and come back to), and the new press only resets the drive, which
    goes on braking to rest (``couch_sim.plant.core.Plant.reset_mode``)."""
    room = Room()
    start_a_long_move(room)
    room.holding = False
    released = room.take(room.ex.enable(False, room.t).actions)
    assert drive_calls(released) == [DriveAction.STOP]
    assert result(released, CorrectionResult.ABORTED).values[StatusKey.REASON] == 'enable released'
    after = room.step()
    after += room.press()  # 10 ms later: the reset waits for the stop's answer
    after += room.answer(DriveAction.STOP)
    after += room.answer(DriveAction.RESET)
    after += room.run(1.0)
    assert drive_calls(after) == [DriveAction.RESET]
    assert room.ex.supervisor.state is MotionState.IDLE and room.ex.drive_ready
    assert not setpoints(released + after)
    assert not [a for a in released + after if isinstance(a, PublishReference)]


def test_the_estop_goes_at_once_past_the_queue_and_again_after_a_reset_answer() -> None:
    room = Room()
    room.drive_report()
    room.press()  # a reset on its way
    room.take(room.ex.enable(False, room.t).actions)  # a stop queued behind it
    room.take(room.ex.enable(True, room.t).actions)  # and a reset
    estop = room.take(room.ex.estop(room.t).actions)
    assert drive_calls(estop) == [DriveAction.ESTOP]  # not behind the reset on its way
    # The drive may have taken the reset after the e-stop: e-stopped again. The stop and
    # reset queued before the e-stop are dropped, never sent.
    assert drive_calls(room.answer(DriveAction.RESET)) == [DriveAction.ESTOP]
    assert drive_calls(room.answer(DriveAction.ESTOP) + room.answer(DriveAction.ESTOP)
                       + room.run(0.5)) == []


def test_a_drive_that_reports_an_estop_estops_the_controller() -> None:
    room = Room()
    start_a_long_move(room)
    actions = room.drive_report('estop', count=1)
    assert 'reports an e-stop' in result(actions, CorrectionResult.ABORTED).values[StatusKey.REASON]
    assert room.ex.supervisor.state is MotionState.ESTOP
    assert drive_calls(actions) == [DriveAction.ESTOP]
    assert room.ex.drive_state == 'estop'


def test_a_drive_report_from_before_the_reset_does_not_stop_the_couch_again() -> None:
    room = Room()
    room.drive_report('stopped', count=0)  # stopped before the press
    room.press()
    assert room.drive_report('stopped', count=0) == []  # late, from before the reset: kept
    room.answer(DriveAction.RESET)  # taken: the kept report is dropped
    room.run(0.1)
    assert room.ex.supervisor.state is MotionState.IDLE
    actions = room.drive_report('stopped', count=1)  # after the reset: followed
    assert room.ex.supervisor.state is MotionState.STOPPED and transitions(actions) == [
        ('idle', 'stopped')]


# ---------------------------------------------------------------- the couch's state


def test_old_or_future_couch_states_are_ignored() -> None:
    room = Room()
    newest_ns = round(room.t * 1e9)
    q = room.q + 0.01
    old = room.ex.joint_state(q, newest_ns - 600_000_000, room.t).why
    assert old == 'stamped 0.600 s before the newest couch state; at most 0.5 s is accepted'
    ahead = room.ex.table_top_pose(np.eye(4), newest_ns + 100_000_000, room.t).why
    assert ahead is not None and 'ahead of this node\'s clock' in ahead
    # A state a little older than the newest is taken as arriving, not as where the couch is.
    assert room.ex.joint_state(q, newest_ns - 1000, room.t).why is None
    room.ready()
    room.request()
    plan = room.ex.plan
    assert plan is not None and plan.move.start == pytest.approx(room.q)


def test_a_request_without_a_table_top_pose_is_refused_for_now() -> None:
    ex = make_executor()
    for k in range(11):  # confirmed joints, no pose
        t_s = T0_S - 0.1 + k * TICK_S
        ex.joint_state(KIN.inverse(np.eye(4)), round(t_s * 1e9), t_s)
    ex.drive_reported([DriveReport('couch_plant', 'running', ResetCount('r', 0))], T0_S)
    (call,) = [a for a in ex.enable(True, T0_S).actions if isinstance(a, CallDrive)]
    ex.drive_answered(call, True, T0_S)
    refused = result(ex.request(UP_2MM, round(T0_S * 1e9), T0_S), CorrectionResult.REJECTED)
    assert refused.values[StatusKey.REASON] == 'no current couch state'
    assert refused.values[StatusKey.RETRY] == 'true'


def test_a_request_with_a_stale_couch_state_waits_and_is_refused_when_the_watchdog_faults() -> None:
    room = Room()
    room.ready()
    room.couch = 'silent'
    room.run(0.45)  # the last state 0.45 s old: still current
    room.t += 0.06
    stamp_ns = round(room.t * 1e9)
    assert room.request(UP_2MM, stamp_ns) == []  # stale: waits for the next punctual tick
    actions = room.step(0.005)
    assert transitions(actions) == [('idle', 'fault')]
    refused = result(actions, CorrectionResult.REJECTED)
    assert refused.values[StatusKey.REASON].startswith('motion not allowed: couch fault '
                                                       '(couch state not arriving')
    assert not setpoints(actions) and room.ex.plan is None


def test_no_couch_state_no_enable() -> None:
    ex = make_executor()
    reply = ex.enable(True, T0_S)
    assert not reply.success and reply.message == 'no couch state arriving: cannot enable'


# ---------------------------------------------------------------- a held-up node


def test_a_request_during_a_hold_up_waits_for_a_punctual_tick() -> None:
    room = Room()
    room.ready()
    room.run(0.1)
    # The node is held up for 0.4 s (more than half the state timeout): the states that
    # arrived meanwhile are still queued; the request comes first and finds them old.
    room.couch = 'silent'
    room.t += 0.6
    assert room.request() == []
    held_up = room.take(room.ex.tick(room.t))
    assert transitions(held_up) == [] and room.ex.supervisor.state is MotionState.IDLE
    assert not results(held_up)  # not served on the tick after the hold-up
    room.couch = 'follow'
    room.feed()  # the queued states come in
    # For one state timeout the watchdogs judge the world as at the last punctual tick,
    # and the request waits; then it is served.
    waiting = room.run(0.49)
    assert results(waiting) == [] and room.ex.waiting_stamp_ns is not None
    served = room.run(0.05)
    assert results(served) == [CorrectionResult.ACCEPTED] and len(setpoints(served)) >= 1


def test_a_reset_answered_during_a_hold_up_leaves_the_request_to_a_punctual_tick() -> None:
    room = Room()
    room.drive_report()
    room.press()
    room.run(0.05)
    room.t += 0.4  # held up
    room.take(room.ex.tick(room.t))
    room.request()
    answer = room.answer(DriveAction.RESET)
    assert results(answer) == [] and room.ex.waiting_stamp_ns is not None
    assert results(room.run(0.6, until=lambda a: bool(results(a)))) == [CorrectionResult.ACCEPTED]


# ---------------------------------------------------------------- stamps and repeats


def test_a_repeated_or_older_request_stamp_is_refused() -> None:
    room = Room()
    room.ready()
    stamp_ns = round(room.t * 1e9)
    room.request(UP_2MM, stamp_ns)
    room.run(2.0, until=settled)
    room.take(room.ex.enable(False, room.t).actions)  # release, and press again
    room.press()
    room.answer(DriveAction.STOP)
    room.answer(DriveAction.RESET)
    duplicate = room.request(UP_2MM, stamp_ns)
    refused = result(duplicate, CorrectionResult.REJECTED)
    assert refused.values[StatusKey.REASON] == 'duplicate request: this stamp was executed already'
    assert refused.values[StatusKey.RETRY] == 'false'
    older = result(room.request(UP_2MM, stamp_ns - 1), CorrectionResult.REJECTED)
    assert older.values[StatusKey.REASON] == 'request older than the last executed one'
    assert not setpoints(room.log[-10:]) and room.ex.plan is None
    # The same request refused again within a second: counted, not reported; the next
    # report after the second says how many were held back.
    assert room.request(UP_2MM, stamp_ns) == []
    assert room.ex.rejected == 3
    room.run(1.01)
    again = result(room.request(UP_2MM, stamp_ns), CorrectionResult.REJECTED)
    assert again.values[StatusKey.REPEATS_HELD_BACK] == '1'
    assert again.message.endswith('(1 more like it since the last report)')
    # A newer stamp still moves the couch: the press is unused.
    assert CorrectionResult.ACCEPTED in results(room.request())


# ---------------------------------------------------------------- bad input


def scaled(factor: float) -> np.ndarray:
    m = UP_2MM.copy()
    m[:3, :3] *= factor
    return m


def nan_in(row: int, column: int) -> np.ndarray:
    m = UP_2MM.copy()
    m[row, column] = math.nan
    return m


@pytest.mark.parametrize(('correction', 'reason'), [
    (nan_in(2, 3), 'malformed correction'),
    (nan_in(0, 0), 'malformed correction'),
    (np.full((4, 4), math.inf), 'malformed correction'),
    (scaled(1.1), 'malformed correction'),
    (pose_from_correction([0.0, 0.0, 0.2], [0, 0, 0]), 'correction translation 200.0 mm exceeds'),
    (pose_from_correction([0.0, 0.0, 0.0], [math.radians(20.0), 0, 0]), 'correction rotation 20.00° exceeds'),
    (pose_from_correction([0.0, 0.0, 0.0], [0, math.radians(9.0), 0]), 'out of reach for the pps couch'),
])
def test_a_bad_correction_is_refused_and_never_moves_the_couch(correction: np.ndarray,
                                                               reason: str) -> None:
    room = Room()
    room.ready()
    actions = room.request(correction)
    refused = result(actions, CorrectionResult.REJECTED)
    assert refused.values[StatusKey.REASON].startswith(reason), refused.values[StatusKey.REASON]
    assert refused.values[StatusKey.RETRY] == 'false' and refused.level is Level.ERROR
    assert not setpoints(actions + room.run(0.5)) and room.ex.plan is None
    assert room.ex.supervisor.state is MotionState.IDLE and transitions(actions) == []
    # Refused before it began: the press is not used, a sound request after it moves.
    assert CorrectionResult.ACCEPTED in results(room.request())


def test_a_request_the_node_could_not_read_is_refused() -> None:
    room = Room()
    room.ready()
    actions = room.take(room.ex.invalid_request('translation x is not finite', 7, room.t))
    refused = result(actions, CorrectionResult.REJECTED)
    assert refused.message == 'rejected: invalid request: translation x is not finite'
    assert refused.values[StatusKey.REQUEST_STAMP_NS] == '7'
    assert not setpoints(actions)


def test_a_request_while_not_enabled_is_refused_for_now() -> None:
    room = Room()
    refused = result(room.request(), CorrectionResult.REJECTED)
    assert refused.values[StatusKey.REASON] == 'motion not allowed: couch disabled (not enabled yet)'
    assert refused.values[StatusKey.RETRY] == 'true'


def test_settings_are_checked() -> None:
    with pytest.raises(SettingsError, match='settle_hold_s must be a finite number > 0, got 0.0'):
        ExecutorSettings(settle_hold_s=0.0)
    with pytest.raises(SettingsError, match='tolerance_m must be a finite number > 0, got nan'):
        ExecutorSettings(tolerance_m=math.nan)
    with pytest.raises(SettingsError, match='following_lag_s must be a finite number >= 0'):
        ExecutorSettings(following_lag_s=-1.0)
    assert ExecutorSettings(following_lag_s=0.0).following_lag_s == 0.0


# ---------------------------------------------------------------- tracking


def tumour(room: Room, position_m: Sequence[float], age_s: float = 0.0) -> list[Action]:
    stamp_ns = round((room.t - age_s) * 1e9)
    return room.take(room.ex.tumour_position(np.asarray(position_m, float), stamp_ns, room.t))


def test_tracking_starts_with_fresh_positions_and_ends_when_they_go_stale() -> None:
    room = Room()
    room.ready()
    shown = tumour(room, [0.003, 0.004, -0.002])
    (error,) = [a for a in shown if isinstance(a, PublishTrackingError)]
    assert error.error_m == pytest.approx([0.003, 0.004, -0.002])  # the couch at its baseline
    actions = room.step()
    assert transitions(actions) == [('idle', 'tracking')]
    (reference,) = [a for a in actions if isinstance(a, PublishReference)]
    # Minus the displacement in the tracked directions (longitudinal, vertical) only.
    assert reference.table_top2room[:3, 3] == pytest.approx([0.0, -0.004, 0.002])
    for _ in range(20):  # 20 Hz for a second
        tumour(room, [0.003, 0.004, -0.002])
        room.run(0.05)
    assert room.ex.supervisor.state is MotionState.TRACKING
    quiet = room.run(1.0)
    stale = [s for s in statuses(quiet, StatusName.MOTION) if s.values[StatusKey.TO] == 'idle']
    assert len(stale) == 1 and 'tracking input stale' in stale[0].values[StatusKey.REASON]
    references = [a for a in quiet if isinstance(a, PublishReference)]
    assert 40 <= len(references) <= 51  # until the positions were 0.5 s old, not after
    assert not [a for a in room.run(0.5) if isinstance(a, PublishReference)]


def test_tracking_waits_for_the_drive_reset_and_for_tracking_enabled() -> None:
    room = Room()
    room.drive_report()
    room.press()  # the reset on its way
    tumour(room, [0.0, 0.002, 0.0])
    assert transitions(room.step()) == [] and room.ex.supervisor.state is MotionState.IDLE
    room.answer(DriveAction.RESET)
    tumour(room, [0.0, 0.002, 0.0])
    assert transitions(room.step()) == [('idle', 'tracking')]

    off = Room(make_executor(settings=ExecutorSettings(tracking_enabled=False)))
    off.ready()
    tumour(off, [0.0, 0.002, 0.0])
    assert off.ex.supervisor.state is MotionState.IDLE and transitions(off.run(0.2)) == []


def test_tracking_soft_stops_after_too_many_refused_positions() -> None:
    room = Room()
    room.ready()
    tumour(room, [0.0, 0.002, 0.0])
    room.step()
    assert room.ex.supervisor.state is MotionState.TRACKING
    actions: list[Action] = []
    for _ in range(3):
        room.t += 0.05
        actions += tumour(room, [0.0, 0.06, 0.0])  # 60 mm: implausible
    assert room.ex.supervisor.state is MotionState.STOPPED
    assert drive_calls(actions) == [DriveAction.STOP]
    (stopped,) = statuses(actions, StatusName.MOTION)
    assert stopped.values[StatusKey.REASON].startswith('tracking stopped: 3 tumour positions or '
                                                       'references refused in a row')
    assert not [a for a in actions if isinstance(a, PublishTrackingError)]


def test_a_tracking_reference_into_a_keep_out_zone_faults() -> None:
    # A wall 10 mm beyond the gantry end of the table top (at 0.6 m): a 12 mm shift toward
    # the gantry reaches into it.
    wall = KeepOutZone('gantry', np.array([-1.0, 0.61, -1.0]), np.array([1.0, 1.0, 1.0]), 0.0)
    room = Room(make_executor([wall]))
    room.ready()
    tumour(room, [0.0, -0.012, 0.0])
    actions = room.step()
    assert room.ex.supervisor.state is MotionState.FAULT
    assert "keep-out zone 'gantry'" in statuses(actions, StatusName.MOTION)[-1].values[StatusKey.REASON]
    assert not [a for a in actions if isinstance(a, PublishReference)]


def test_tracking_after_an_aborted_correction_starts_where_the_couch_stands() -> None:
    room = Room()
    room.ready()
    room.request()
    assert settled(room.run(2.0, until=settled))
    assert room.ex.last_target is not None  # tracking would move about the settled target
    room.take(room.ex.enable(False, room.t).actions)
    room.press()
    room.answer(DriveAction.STOP)
    room.answer(DriveAction.RESET)
    room.request(pose_from_correction([0.0, 0.04, 0.0], [0, 0, 0]))
    room.run(0.6)
    room.take(room.ex.stop(room.t).actions)  # aborted part way
    assert room.ex.last_target is None
    stood = KIN.forward(room.q)
    room.take(room.ex.enable(False, room.t).actions)
    room.press()
    room.answer(DriveAction.STOP)
    room.answer(DriveAction.RESET)
    tumour(room, [0.0, 0.0, 0.0])
    room.step()
    assert room.ex.supervisor.state is MotionState.TRACKING
    assert room.ex.tracking.baseline == pytest.approx(stood)
    assert pose_residual(room.ex.tracking.baseline, UP_2MM)[0] > 0.01


def test_a_tracking_reference_out_of_reach_is_refused_and_soon_stops_tracking() -> None:
    room = Room(table_top=pose_from_correction([0.0, 0.0, 0.275], [0, 0, 0]))  # 5 mm from the top
    room.ready()
    tumour(room, [0.0, 0.0, -0.01])  # the couch would go up 10 mm: beyond its stroke
    actions = room.run(0.03)
    assert not [a for a in actions if isinstance(a, PublishReference)]
    assert room.ex.supervisor.state is MotionState.STOPPED
    (stopped,) = [s for s in statuses(actions, StatusName.MOTION)
                  if s.values[StatusKey.TO] == 'stopped']
    assert 'tracking reference out of reach' in stopped.values[StatusKey.REASON]


def test_a_malformed_tumour_position_is_counted_as_refused() -> None:
    room = Room()
    room.ready()
    assert room.take(room.ex.tumour_malformed('frame map', room.t)) == []
    assert room.ex.gate.consecutive == 1 and room.ex.gate.counts.count == 1


# ---------------------------------------------------------------- no restart without a press


def answer_calls(room: Room) -> list[Action]:
    """The drive answers every call on its way (taken), and the ones sent meanwhile."""
    out: list[Action] = []
    while room.calls:
        out += room.answer(room.calls[0].action)
    return out


def stream(room: Room, seconds: float, position_m: Sequence[float]) -> list[Action]:
    """Fresh tumour positions at 20 Hz for ``seconds``, ticking (and refreshing a held
    enable) between them; all the actions."""
    out: list[Action] = []
    for _ in range(round(seconds / 0.05)):
        out += tumour(room, position_m)
        out += room.run(0.05)
    return out


#: Each stopping event while tracking (the operator's, the drive's own, a watchdog's, the
#: tumour input's), whether it needs a reset, and the refusal's reason after it.
EVENTS = {
    'e-stop': (True, 'held since before the e-stop'),
    'stop': (False, 'held since before the stop'),
    'stop, reset': (True, 'held since before the stop'),
    "the drive's e-stop": (True, 'held since before the e-stop'),
    "the drive's stop": (False, 'held since before the stop'),
    "the drive's fault": (True, 'held since before the fault'),
    'couch state lost': (True, 'held since before the fault'),
    'tumour positions refused': (False, 'held since before the stop'),
}


def stop_tracking(room: Room, event: str) -> str:
    """Track (the enable held and refreshed), then ``event``, and its reset if it needs one
    (1.2 s later, past the e-stop's reset hold), the refreshes going on. Returns the reason
    the refreshes are refused with now."""
    room.ready()
    stream(room, 0.2, [0.0, 0.0, 0.0])
    assert room.ex.supervisor.state is MotionState.TRACKING
    needs_reset, why = EVENTS[event]
    if event == 'e-stop':
        room.take(room.ex.estop(room.t).actions)
    elif event.startswith('stop'):
        room.take(room.ex.stop(room.t).actions)
    elif event.startswith("the drive's"):
        state = {'e-stop': 'estop', 'stop': 'stopped', 'fault': 'fault'}[event.split()[-1]]
        room.drive_report(state, count=1)  # after the press's reset (count 0 → 1)
    elif event == 'couch state lost':
        room.couch = 'silent'
        stream(room, 0.6, [0.0, 0.0, 0.0])
        room.couch = 'follow'
    else:
        for _ in range(3):
            room.t += 0.05
            tumour(room, [0.0, 0.06, 0.0])  # 60 mm: implausible
    assert room.ex.supervisor.state not in (MotionState.IDLE, MotionState.TRACKING)
    answer_calls(room)
    stream(room, 1.2, [0.0, 0.003, 0.0])  # the tumour moves on; the couch must not
    if needs_reset:
        reply = room.ex.reset(room.t)
        assert reply.success, reply.message
        room.take(reply.actions)
        answer_calls(room)
    return why


@pytest.mark.parametrize('event', EVENTS)
def test_tracking_does_not_restart_on_a_refresh_of_an_enable_held_across_a_stop(
        event: str) -> None:
    room = Room()
    why = stop_tracking(room, event)
    start = len(room.log)
    for _ in range(4):  # for 2 s, fresh positions 3 mm off and the enable refreshed
        reply = room.ex.enable(True, room.t)
        assert not reply.success and why in reply.message, reply.message
        assert 'release it and press it again' in reply.message
        room.take(reply.actions)
        stream(room, 0.5, [0.0, 0.003, 0.0])
    after = room.log[start:]
    assert room.ex.supervisor.state not in (MotionState.IDLE, MotionState.TRACKING)
    assert not [a for a in after if isinstance(a, PublishReference | PublishSetpoint)]
    assert DriveAction.RESET not in drive_calls(after)  # nor is the drive made to run
    assert transitions(after) == []
    assert result(room.request(UP_2MM), CorrectionResult.REJECTED).values[StatusKey.RETRY] == 'true'


@pytest.mark.parametrize('event', EVENTS)
def test_tracking_restarts_after_the_enable_is_released_and_pressed_again(event: str) -> None:
    room = Room()
    stop_tracking(room, event)
    room.take(room.ex.enable(False, room.t).actions)
    answer_calls(room)
    room.press()
    answer_calls(room)
    actions = stream(room, 0.2, [0.0, 0.003, 0.0])
    assert ('idle', 'tracking') in transitions(actions)
    assert [a for a in actions if isinstance(a, PublishReference)]


@pytest.mark.parametrize('event', EVENTS)
def test_tracking_restarts_after_the_enable_is_let_go_released_and_pressed_again(
        event: str) -> None:
    """Let go (not refreshed for longer than the timeout), the hold lapses; a lapse is no
    release (issue 32: the next true was a press), so a true is refused until a false, and
    the true after the false restarts tracking."""
    room = Room()
    stop_tracking(room, event)
    room.holding = False  # not refreshed for longer than the timeout (0.5 s)
    let_go = stream(room, 0.7, [0.0, 0.003, 0.0])
    assert not [a for a in let_go if isinstance(a, PublishReference | PublishSetpoint)]
    assert room.ex.enable(True, room.t).message == LAPSED
    room.take(room.ex.enable(False, room.t).actions)
    answer_calls(room)
    room.press()
    answer_calls(room)
    actions = stream(room, 0.2, [0.0, 0.003, 0.0])
    assert ('idle', 'tracking') in transitions(actions)
    assert [a for a in actions if isinstance(a, PublishReference)]


#: What a true after a lapse of the enable (0.5 s) is refused with.
LAPSED = ('the enable lapsed (not refreshed within 0.5 s: a lost link or a stopped client); '
          'release it and press it again')


def test_tracking_does_not_restart_on_the_trues_after_a_lapse_of_the_enable() -> None:
    """Issue 32: the link from the console is cut while the operator holds the pendant and
    the couch tracks; the hold lapses and tracking soft-stops. The tumour positions keep
    arriving fresh (the imaging is on the couch's side of the cut), and when the link
    returns the pendant's refreshes arrive: they are no press. Tracking does not restart,
    no reference goes out and the drive is not reset, until a false and a true."""
    room = Room()
    room.ready()
    stream(room, 0.2, [0.0, 0.0, 0.0])
    assert room.ex.supervisor.state is MotionState.TRACKING
    room.holding = False  # the link is cut: no refresh reaches the controller
    start = len(room.log)
    cut = stream(room, 0.7, [0.0, 0.003, 0.0])
    assert ('tracking', 'disabled') in transitions(cut)
    assert room.ex.supervisor.reason == 'enable not refreshed within 0.5 s'
    assert DriveAction.STOP in drive_calls(cut)
    answer_calls(room)
    for _ in range(20):  # the link is back: the pendant's refreshes, for 2 s
        reply = room.ex.enable(True, room.t)
        assert (reply.success, reply.message, reply.actions) == (False, LAPSED, [])
        stream(room, 0.1, [0.0, 0.003, 0.0])
    after = room.log[start:]
    (lapse,) = statuses(after, StatusName.MOTION)  # tracking → disabled
    since = after[after.index(lapse):]
    assert not [a for a in since if isinstance(a, PublishReference | PublishSetpoint)]
    assert DriveAction.RESET not in drive_calls(after)
    assert room.ex.supervisor.state is MotionState.DISABLED
    assert transitions(after) == [('tracking', 'disabled')]
    refused = result(room.request(UP_2MM), CorrectionResult.REJECTED)
    assert refused.values[StatusKey.REASON].startswith('motion not allowed: couch disabled')
    # Released and pressed again: tracking resumes.
    room.take(room.ex.enable(False, room.t).actions)
    assert room.ex.supervisor.lapsed is None
    room.press()
    assert DriveAction.RESET in drive_calls(room.log[-3:])
    answer_calls(room)
    actions = stream(room, 0.2, [0.0, 0.003, 0.0])
    assert ('idle', 'tracking') in transitions(actions)
    assert [a for a in actions if isinstance(a, PublishReference)]


def test_refreshes_queued_behind_a_hold_up_of_the_node_are_no_lapse() -> None:
    """The node held up 0.7 s (longer than the enable timeout) while the operator held the
    enable: the refreshes sent meanwhile arrive after the tick that ends the hold-up, which
    judges the enable as at the last punctual tick. No lapse, no stop."""
    room = Room()
    room.ready()
    stream(room, 0.2, [0.0, 0.0, 0.0])
    assert room.ex.supervisor.state is MotionState.TRACKING
    room.t += 0.7
    held_up = room.take(room.ex.tick(room.t))
    # The tumour positions are 0.7 s old: tracking holds (ends), motion stays enabled.
    assert transitions(held_up) == [('tracking', 'idle')]
    reply = room.ex.enable(True, room.t)  # the queued refreshes come in
    assert reply.success, reply.message
    room.take(reply.actions)
    room.pressed_s = room.t
    actions = stream(room, 1.0, [0.0, 0.0, 0.0])
    assert room.ex.supervisor.lapsed is None
    assert transitions(actions) == [('idle', 'tracking')]  # with the fresh positions
    assert DriveAction.STOP not in drive_calls(held_up + actions)


def test_a_correction_does_not_start_on_a_refresh_after_an_estop_and_its_reset() -> None:
    room = Room()
    start_a_long_move(room)
    room.take(room.ex.estop(room.t).actions)
    answer_calls(room)
    room.run(1.2)
    room.take(room.ex.reset(room.t).actions)
    answer_calls(room)
    room.run(0.3)  # refreshed
    refused = result(room.request(UP_2MM), CorrectionResult.REJECTED)
    assert refused.values[StatusKey.REASON].startswith('motion not allowed: couch disabled')
    assert not setpoints(room.run(1.0))
    room.take(room.ex.enable(False, room.t).actions)
    room.press()
    answer_calls(room)
    assert result(room.request(UP_2MM), CorrectionResult.ACCEPTED)


def test_a_refused_state_stamped_ahead_does_not_hide_the_couch_s_own() -> None:
    """A spoofed joint state and pose 10 mm off, stamped 40 ms ahead of the couch: refused,
    and the couch's own states after it, stamped before it, are still believed."""
    room = Room()
    room.ready()
    ahead_ns = round((room.t + 0.04) * 1e9)
    spoof = room.q + 0.01
    joints = room.take(room.ex.joint_state(spoof, ahead_ns, room.t))
    assert joints.why is not None and joints.why.startswith('joint ') and ' moved ' in joints.why
    pose = room.take(room.ex.table_top_pose(KIN.forward(spoof), ahead_ns, room.t))
    assert pose.why is None  # its joint state was refused: it never pairs, never believed
    room.run(0.03)
    believed = room.ex.states.last
    assert believed is not None and believed[0] == round(room.t * 1e9) < ahead_ns
    assert room.ex.table_top2room == pytest.approx(KIN.forward(room.q))
    assert room.ex.supervisor.state is MotionState.IDLE


def test_hold_ups_that_keep_coming_do_not_hide_a_silent_couch_from_the_watchdog() -> None:
    """Each hold-up (a tick more than half the state timeout after the last) lets the
    watchdogs judge the world as at the last punctual tick for one state timeout; hold-ups
    of 0.3 s every 0.35 s must not extend it: a couch silent while moving faults within
    three state timeouts (and a hold-up's step)."""
    room = Room()
    room.ready()
    room.request(pose_from_correction([0.0, 0.05, 0.0], [0.0, 0.0, 0.0]))
    assert room.ex.supervisor.state is MotionState.MOVING
    room.couch = 'silent'
    silent_s, faulted_s = room.t, None
    while room.t - silent_s < 3.0:
        room.step(0.3)  # a hold-up
        room.step(0.05)
        if room.ex.supervisor.state is MotionState.FAULT:
            faulted_s = room.t
            break
    assert faulted_s is not None and faulted_s - silent_s <= 1.5 + 0.35, faulted_s
    assert 'couch state not arriving' in room.ex.supervisor.reason


def test_spoofed_future_poses_in_bursts_neither_fault_nor_block_the_couch() -> None:
    """Bursts of table-top poses 2 cm off, stamped a few ms ahead (a publisher on the drive's
    topic), beside the drive's own states: each spoof is refused, none is believed, and
    corrections are still planned: a pose fault, when there is one, is always the
    supervisor's (it once stayed in the cross-check alone and refused every correction as
    unconfirmed, silently)."""
    room = Room()
    room.ready()
    for k in range(30):
        now_ns = round(room.t * 1e9)
        # The drive's pose before its joint state (the executor may take them in either
        # order), then a flood of spoofs stamped 5 to 45 ms ahead, then the joint state.
        next_ns = now_ns + 10_000_000
        pose = KIN.forward(room.q)
        room.t += TICK_S
        room.take(room.ex.table_top_pose(pose, next_ns, room.t))
        for j in range(20):
            far = pose.copy()
            far[0, 3] += 0.02
            room.take(room.ex.table_top_pose(far, next_ns + (5 + 2 * j) * 1_000_000, room.t))
        room.take(room.ex.joint_state(room.q, next_ns, room.t))
        room.take(room.ex.tick(room.t))
        if k % 10 == 0:
            room.take(room.ex.enable(True, room.t).actions)
        assert room.ex.poses.fault is None or room.ex.supervisor.state is MotionState.FAULT
    assert room.ex.poses.refused > 0 and room.ex.poses.fault is None
    assert room.ex.table_top2room == pytest.approx(KIN.forward(room.q))
    assert room.ex.state_unconfirmed is None
    room.request()
    assert room.ex.plan is not None
