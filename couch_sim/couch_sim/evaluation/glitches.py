"""A glitching encoder between the controller and the simulated couch, in simulated time.

The controller's core (``couch_controller.executor.CorrectionExecutor``) drives the
simulated couch (``couch_sim.plant.core.Plant``, 1 kHz) as ``couch_controller`` and
``couch_plant`` do across processes: setpoints and references, stop / e-stop / reset,
the enable refreshed, drive reports, joint states and the table-top pose at 100 Hz.
Between the couch and the controller the reported joints jump by an offset for a while,
with the table-top pose computed from the jumped joints, as a glitch behind a valid
checksum would be (:class:`GlitchRoom`); :func:`run_case` runs one case of issue 31's
matrix (holding, tracking a still tumour, or a correction requested before or during the
glitch) and returns where the couch truly ended, what faulted and what was reported
settled. ``test/adversarial/test_glitches.py`` checks every case;
``bench/bench_glitches.py`` prints the matrix.

No ROS, no clock: the plant's steps are the time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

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
    fault_after_s: float | None = None  # the first fault, after the glitch began, s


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
        self.first_fault_s: float | None = None  # when the first fault was reported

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
                if (action.name == StatusName.MOTION and self.first_fault_s is None
                        and action.values.get(StatusKey.TO) == 'fault'):
                    self.first_fault_s = self.t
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
        glitch = self.glitch
        after = (None if self.first_fault_s is None or glitch is None
                 else self.first_fault_s - glitch[0])
        return Outcome(pose_residual(self.expected, self.true_pose())[0], faults,
                       self.settled_off_m, results, after)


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
        request_at = glitch_s - 0.15  # mid-move when the glitch comes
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


SITUATIONS = ('holding', 'tracking', 'correction before', 'correction during')
DURATIONS_S = (ONE_FRAME, 0.1, 0.5, 2.0)
SIZES_M = (0.001, 0.01, 0.05)
