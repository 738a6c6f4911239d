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

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from couch_controller.correction import CorrectionPlanner
from couch_controller.drive_reports import DriveReport
from couch_controller.executor import (
    Action,
    CallDrive,
    CorrectionExecutor,
    PublishReference,
    PublishSetpoint,
    PublishStatus,
)
from couch_controller.motion import DriveAction, MotionState, Supervisor, SupervisorSettings, ZoneGuard
from couch_controller.prediction import make_predictor
from couch_controller.tracking import TrackingController
from couch_controller.tumour_input import TumourGate, TumourLimits
from couch_interfaces.drive_resets import ResetCount
from couch_interfaces.statuses import CorrectionResult, StatusKey, StatusName
from couch_kinematics.errors import KinematicsError
from couch_kinematics.poses import pose_from_correction, pose_residual
from couch_sim.errors import CommandError
from couch_sim.plant.core import Plant, PlantMode
from couch_sim.plant.parameters import PlantParameters

T0_S = 100.0  # the simulated clock at the start, s
STATE_EVERY = 10  # plant steps (ms) between joint states, and between control ticks
CORRECTION = pose_from_correction([0.0, 0.002, 0.003], np.radians([0.0, 0.0, 0.0]))
TOLERANCE_M = 1e-4
GLITCH_AT_S = 1.0  # after the enable's press and the drive's reset
ONE_FRAME = 0.0  # a glitch of a single state

PARAMS = PlantParameters.load(model='hexapod')
DRIVE_STATES = {PlantMode.RUNNING: 'running', PlantMode.STOPPED: 'stopped',
                PlantMode.ESTOPPED: 'estop'}


@dataclass
class Outcome:
    final_m: float  # the true table top's distance from where it should be, m
    faults: list[str] = field(default_factory=list)  # the motion faults, with reasons
    settled_off_m: list[float] = field(default_factory=list)  # true residuals when settled
    results: list[str] = field(default_factory=list)  # correction results reported


class GlitchRoom:
    """The controller's core and the simulated couch, and a glitch between them."""

    def __init__(self) -> None:
        self.plant = Plant(PARAMS)
        self.kin = self.plant.kinematics
        planner = CorrectionPlanner(self.kin, self.kin.velocity_limits,
                                    self.kin.acceleration_limits, ZoneGuard(), 0.1,
                                    math.radians(10.0))
        supervisor = Supervisor(SupervisorSettings(0.5, 0.5, (0.01,) * 6))
        tracking = TrackingController(make_predictor('none'), ('longitudinal', 'vertical'),
                                      lag_s=0.2, estimate_lag=False, stale_after_s=0.5)
        self.ex = CorrectionExecutor(planner, supervisor, tracking, TumourGate(TumourLimits()))
        self.resets = 0
        self.calls: list[CallDrive] = []
        self.statuses: list[PublishStatus] = []
        self.settled_off_m: list[float] = []
        self.glitch: tuple[float, float, np.ndarray] | None = None  # from, to, offset
        self.tumour = False
        self.expected = self.kin.forward(self.plant.joints[0])

    @property
    def t(self) -> float:
        return T0_S + self.plant.time_s

    def true_pose(self) -> np.ndarray:
        return self.kin.forward(self.plant.joints[0])

    def perform(self, actions: list[Action]) -> None:
        for action in actions:
            if isinstance(action, PublishSetpoint):
                try:
                    self.plant.set_joint_reference(action.position)
                except CommandError:
                    pass  # stopped: the drive refuses, as couch_plant does
            elif isinstance(action, PublishReference):
                try:
                    self.plant.set_pose_reference(action.table_top2room)
                except CommandError:
                    pass
            elif isinstance(action, CallDrive):
                self.calls.append(action)
            elif isinstance(action, PublishStatus):
                self.statuses.append(action)
                result = action.values.get(StatusKey.RESULT)
                if result == CorrectionResult.SETTLED.value:
                    self.settled_off_m.append(pose_residual(self.expected, self.true_pose())[0])

    def answer_calls(self) -> None:
        while self.calls:
            call = self.calls.pop(0)
            if call.action is DriveAction.STOP:
                self.plant.stop()
            elif call.action is DriveAction.ESTOP:
                self.plant.estop()
            else:
                self.plant.reset_mode()
                self.resets += 1
            self.perform(self.ex.drive_answered(call, True, self.t))

    def report(self) -> None:
        report = DriveReport('couch_plant', DRIVE_STATES[self.plant.mode],
                             ResetCount('sim', self.resets))
        self.perform(self.ex.drive_reported([report], self.t))

    def states(self) -> None:
        """The couch's joint state and table-top pose, glitched while the glitch lasts."""
        q = self.plant.joints[0].copy()
        pose: np.ndarray | None = self.plant.table_top_poses()[0]
        glitch = self.glitch
        if glitch is not None and glitch[0] <= self.t <= glitch[1] + 1e-9:
            q = q + glitch[2]
            try:
                pose = self.kin.forward(q)  # consistent with the glitched joints
            except KinematicsError:
                pose = None  # no pose: the drive could report none
        stamp_ns = round(self.t * 1e9)
        self.perform(self.ex.joint_state(q, stamp_ns, self.t).actions)
        if pose is not None:
            self.perform(self.ex.table_top_pose(pose, stamp_ns, self.t).actions)

    def run_until(self, end_s: float, request_at_s: float | None = None) -> None:
        while self.t < end_s - 1e-9:
            self.plant.run(STATE_EVERY)
            ms = round(self.plant.time_s * 1e3)
            self.states()
            if request_at_s is not None and self.t >= request_at_s - 1e-9:
                self.perform(self.ex.request(CORRECTION, round(self.t * 1e9), self.t))
                request_at_s = None
            if ms % 100 == 0:
                self.perform(self.ex.enable(True, self.t).actions)
                self.report()
                if self.tumour:
                    self.perform(self.ex.tumour_position(np.zeros(3), round(self.t * 1e9),
                                                         self.t))
            self.perform(self.ex.tick(self.t))
            self.answer_calls()

    def start(self) -> None:
        """The couch reports, the operator presses the enable, the drive takes the reset."""
        self.run_until(T0_S + 0.3)
        self.perform(self.ex.enable(True, self.t).actions)
        self.answer_calls()
        assert self.ex.supervisor.state is MotionState.IDLE, self.ex.supervisor.reason
        self.expected = self.true_pose()

    def outcome(self) -> Outcome:
        faults = [s.values[StatusKey.REASON] for s in self.statuses
                  if s.name == StatusName.MOTION and s.values.get(StatusKey.TO) == 'fault']
        results = [s.values[StatusKey.RESULT] for s in self.statuses
                   if StatusKey.RESULT in s.values]
        return Outcome(pose_residual(self.expected, self.true_pose())[0], faults,
                       self.settled_off_m, results)


def glitch_offset(size_m: float, joints: str) -> np.ndarray:
    offset = np.zeros(6)
    if joints == 'one':
        offset[2] = size_m
    else:
        offset[:] = size_m
    return offset


def run_case(situation: str, size_m: float, joints: str, duration_s: float) -> Outcome:
    room = GlitchRoom()
    room.start()
    glitch_s = T0_S + GLITCH_AT_S
    request_at = None
    if situation == 'tracking':
        room.tumour = True
    elif situation == 'correction before':
        request_at = glitch_s - 0.3  # mid-move when the glitch comes
    elif situation == 'correction during':
        request_at = glitch_s + 0.005  # just after the first glitched state
    room.run_until(glitch_s - 0.3 if request_at is None else request_at - 0.01)
    if situation == 'tracking':
        assert room.ex.supervisor.state is MotionState.TRACKING, room.ex.supervisor.reason
    start = room.true_pose()
    room.expected = CORRECTION @ start if request_at is not None else start
    room.glitch = (glitch_s, glitch_s + duration_s, glitch_offset(size_m, joints))
    room.run_until(glitch_s + duration_s + 4.0, request_at)
    return room.outcome()


SITUATIONS = ['holding', 'tracking', 'correction before', 'correction during']
DURATIONS = [ONE_FRAME, 0.1, 0.5, 2.0]


@pytest.mark.parametrize('duration_s', DURATIONS, ids=lambda d: 'one frame' if d == 0 else f'{d:g} s')
@pytest.mark.parametrize('joints', ['one', 'all'])
@pytest.mark.parametrize('size_m', [0.001, 0.01, 0.05], ids=lambda s: f'{s * 1e3:g} mm')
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
