"""The e-stop wins every race: a stateful randomized test of the motion supervisor.

Hypothesis drives the supervisor with every interleaving of the operator's inputs (enable
pressed and released, stop, e-stop, reset, with and without couch state), the watchdogs'
ticks, corrections and tracking beginning and ending, outside faults, and time passing. A
model of the drive applies the drive actions the supervisor emits, in order. Whatever the
interleaving:

- while an e-stop is latched (no reset accepted since), the supervisor is in ``estop``, may
  not move, and the drive, having applied every action, is e-stopped;
- a reset accepted while e-stopped comes at least the hold after the last e-stop;
- at most one correction begins per press of the enable;
- no restart without a new press: while the enable is held since before a stop, e-stop or
  fault (or was pressed while an e-stop or fault was latched), the supervisor may not move,
  whatever resets came meanwhile; the hold ends only with a false or a tick that finds it
  not refreshed within the timeout (a lapse), and a press after that, couch state arriving,
  enables;
- a lapse is no release (issue 32): after it every true is refused with the lapse's reason,
  and the supervisor may not move, until a false.
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from couch_controller.motion import (
    ACTIVE,
    MotionRefused,
    MotionState,
    Supervisor,
    SupervisorSettings,
)

HOLD_S = 1.0
TIMEOUT_S = 0.5


class SupervisorRaces(RuleBasedStateMachine):
    def __init__(self) -> None:
        super().__init__()
        self.sup = Supervisor(SupervisorSettings(enable_timeout_s=TIMEOUT_S, state_timeout_s=0.5,
                                                 estop_reset_hold_s=HOLD_S))
        self.t = 0.0
        self.latched = False
        self.last_estop_s = -np.inf
        self.drive = 'running'
        self.begun_this_press = 0
        # The model of the hold: on from a true until a false or a tick past the timeout;
        # across: it was on at a stopping event, or began while one was latched.
        self.held = False
        self.last_true_s = -np.inf
        self.across = False
        # A tick found the hold not refreshed within the timeout; ended only by a false.
        self.lapsed = False

    def stopping_event(self) -> None:
        if self.held:
            self.across = True

    def apply_drive_actions(self) -> None:
        while self.sup.drive_actions:
            action = self.sup.drive_actions.popleft()
            if action == 'estop':
                self.drive = 'estop'
            elif action == 'reset':
                self.drive = 'running'
            elif action == 'stop' and self.drive != 'estop':
                self.drive = 'stopped'

    @rule(dt=st.floats(0.0, 1.5))
    def time_passes(self, dt: float) -> None:
        self.t += dt

    @rule(on=st.booleans(), state_ok=st.booleans())
    def enable(self, on: bool, state_ok: bool) -> None:
        before = self.sup.state
        accepted, message = self.sup.enable(self.t, on, state_ok)
        if before in (MotionState.DISABLED, MotionState.STOPPED) and \
                self.sup.state is MotionState.IDLE:
            self.begun_this_press = 0
        if not on:
            self.held = self.across = self.lapsed = False
            return
        if self.lapsed:
            assert not accepted and message.startswith('the enable lapsed'), message
            assert self.sup.state is before
            return  # no press, no refresh
        self.held, self.last_true_s = True, self.t
        if before in (MotionState.ESTOP, MotionState.FAULT):
            self.across = True
        if self.across:
            assert not accepted and 'press it again' in message, message
        elif state_ok and before not in (MotionState.ESTOP, MotionState.FAULT):
            assert accepted and self.sup.state in ACTIVE, message

    @rule()
    def stop(self) -> None:
        self.stopping_event()
        self.sup.stop(self.t)

    @rule()
    def estop(self) -> None:
        self.stopping_event()
        self.sup.estop(self.t)
        self.latched, self.last_estop_s = True, self.t

    @rule(state_ok=st.booleans())
    def reset(self, state_ok: bool) -> None:
        was = self.sup.state
        accepted, _ = self.sup.reset(self.t, state_ok)
        if was is MotionState.ESTOP and accepted:
            assert self.t - self.last_estop_s >= HOLD_S
            self.latched = False

    @rule(age=st.one_of(st.none(), st.floats(0.0, 1.0)),
          following=st.one_of(st.none(), st.floats(0.0, 0.02)))
    def tick(self, age: float | None, following: float | None) -> None:
        error = None if following is None else np.full(6, following)
        before = self.sup.state
        self.sup.tick(self.t, age, error)
        if self.held and self.t > self.last_true_s + TIMEOUT_S:
            self.held = self.across = False  # lapsed: no release
            self.lapsed = True
        if self.sup.state is MotionState.FAULT and before is not MotionState.FAULT:
            self.stopping_event()

    @rule(mode=st.sampled_from([MotionState.MOVING, MotionState.TRACKING]))
    def begin(self, mode: MotionState) -> None:
        try:
            self.sup.begin(self.t, mode)
        except MotionRefused:
            return
        assert not self.latched
        assert not self.across
        assert not self.lapsed
        if mode is MotionState.MOVING:
            self.begun_this_press += 1
            assert self.begun_this_press <= 1

    @rule(mode=st.sampled_from([MotionState.MOVING, MotionState.TRACKING]))
    def end(self, mode: MotionState) -> None:
        self.sup.end(self.t, mode, 'ended')

    @precondition(lambda self: self.sup.state is not MotionState.ESTOP)
    @rule()
    def fault(self) -> None:
        self.stopping_event()
        self.sup.fault(self.t, 'an outside fault')

    @invariant()
    def an_estop_holds_until_an_accepted_reset(self) -> None:
        self.apply_drive_actions()
        if self.latched:
            assert self.sup.state is MotionState.ESTOP
            assert not self.sup.may_move
            assert self.drive == 'estop'

    @invariant()
    def no_restart_without_a_new_press(self) -> None:
        if self.across or self.lapsed:
            assert self.sup.state not in ACTIVE
        assert self.sup.enable_held == self.held
        assert (self.sup.held_across is not None) == self.across
        assert (self.sup.lapsed is not None) == self.lapsed


TestSupervisorRaces = SupervisorRaces.TestCase
TestSupervisorRaces.settings = settings(max_examples=300, stateful_step_count=40,
                                        deadline=None,
                                        suppress_health_check=[HealthCheck.too_slow])
