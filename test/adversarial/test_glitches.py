"""A glitching encoder never ends in a wrong position reported as settled (issue 31).

The controller's core (``CorrectionExecutor``) drives the simulated couch (``Plant``, the
hexapod, 1 kHz) in simulated time, without ROS, as ``couch_controller`` and ``couch_plant``
do: setpoints and references, stop / e-stop / reset, the enable refreshed, drive reports,
joint states and the table-top pose at 100 Hz. Between the couch and the controller the
reported joints jump (1, 10, 50 mm, on one joint or on all, with the table-top pose
computed from the jumped joints, as a glitch behind a valid checksum would be) for one
frame, 0.1 s, 0.5 s or 2 s, while the couch holds, tracks a still tumour, or executes a
correction requested before the glitch or during it.

Every case must end where the correction (or the hold) should have put the couch, within
0.1 mm, or with an encoder fault that says why; a correction is never reported settled
away from its target; a one-frame glitch stops nothing. In simulated time: no load can
bend it.
"""

from __future__ import annotations

import numpy as np
import pytest

from couch_controller.motion import MotionState
from couch_interfaces.statuses import CorrectionResult
from couch_kinematics.poses import pose_from_correction
from couch_sim.evaluation.glitches import (
    CORRECTION,
    DURATIONS_S,
    GLITCH_AT_S,
    ONE_FRAME,
    SITUATIONS,
    SIZES_M,
    T0_S,
    TOLERANCE_M,
    GlitchRoom,
    glitch_offset,
    run_case,
)


@pytest.mark.parametrize('duration_s', DURATIONS_S, ids=lambda d: 'one frame' if d == 0 else f'{d:g} s')
@pytest.mark.parametrize('joints', ['one', 'all'])
@pytest.mark.parametrize('size_m', SIZES_M, ids=lambda s: f'{s * 1e3:g} mm')
@pytest.mark.parametrize('situation', SITUATIONS)
def test_a_glitch_never_ends_off_target_without_a_fault(situation: str, size_m: float,
                                                         joints: str, duration_s: float) -> None:
    outcome = run_case(situation, size_m, joints, duration_s)
    assert all(off <= TOLERANCE_M for off in outcome.settled_off_m), outcome  # never settled off
    encoder = [f for f in outcome.faults if f.startswith('encoder fault: ')]
    if outcome.final_m > TOLERANCE_M:
        assert encoder, outcome  # a fault says why the couch is not where it should be
    if duration_s == ONE_FRAME:
        # A single glitched state stops nothing: the correction settles where it should.
        assert not outcome.faults, outcome
        assert outcome.final_m <= TOLERANCE_M, outcome
        if situation.startswith('correction'):
            assert outcome.results[-1] == CorrectionResult.SETTLED.value, outcome
    else:
        # A glitch of 0.1 s or more is an encoder fault, wherever it comes.
        assert encoder and 'implausible couch states' in encoder[0], outcome


@pytest.mark.parametrize('situation', ['correction before', 'correction during'])
def test_the_encoder_fault_is_reset_and_the_next_correction_is_planned_from_the_true_state(
        situation: str) -> None:
    """After the fault and the operator's reset, the states are judged afresh; a new
    press and request move the couch by the correction from where it truly stands."""
    room = GlitchRoom()
    room.start()
    glitch_s = T0_S + GLITCH_AT_S
    room.glitch = (glitch_s, glitch_s + 0.5, glitch_offset(0.01, 'all'))
    room.run_until(glitch_s + 1.0, glitch_s - 0.3 if situation == 'correction before'
                   else glitch_s + 0.005)
    assert room.ex.supervisor.state is MotionState.FAULT
    reply = room.ex.reset(room.t)
    assert reply.success, reply.message
    room.perform(reply.actions)
    room.answer_calls()
    room.perform(room.ex.enable(False, room.t).actions)
    room.run_until(room.t + 0.3)
    room.perform(room.ex.enable(True, room.t).actions)
    room.answer_calls()
    room.expected = CORRECTION @ room.true_pose()
    room.run_until(room.t + 4.0, room.t + 0.2)
    outcome = room.outcome()
    assert outcome.results[-1] == CorrectionResult.SETTLED.value, outcome
    assert outcome.final_m <= TOLERANCE_M, outcome


def test_the_couch_s_own_motion_is_never_refused() -> None:
    """No cost in the normal path: corrections of every size the planner takes, and a stop at
    speed, produce no refused state at 1.5 × the limits."""
    room = GlitchRoom()
    room.start()
    for k, shift in enumerate([(0.004, -0.012, 0.006), (-0.01, 0.02, -0.01), (0.0, 0.0, 0.03)]):
        correction = pose_from_correction(shift, np.radians([1.5, 0.4, -0.6]) * (-1) ** k)
        room.perform(room.ex.enable(False, room.t).actions)
        room.run_until(room.t + 0.2)
        room.perform(room.ex.enable(True, room.t).actions)
        room.answer_calls()
        room.perform(room.ex.request(correction, round(room.t * 1e9), room.t))
        room.run_until(room.t + (4.0 if k < 2 else 0.6))
    room.perform(room.ex.stop(room.t).actions)  # mid-move at speed
    room.answer_calls()
    room.run_until(room.t + 2.0)
    assert room.ex.states.refused == 0, room.ex.states.last_refusal
    assert room.ex.poses.refused == 0, room.ex.poses.last_refusal
    assert room.outcome().results.count(CorrectionResult.SETTLED.value) == 2
