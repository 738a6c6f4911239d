"""The simulated couch: internal controller and mechanics, stepped at a fixed 1 ms.

Signal flow (Jöhl et al., Fig. 2 and 4): table-top pose reference (or joint setpoint) →
command transport delay → reference conversion (inverse kinematics) → trajectory
generator (per-joint speed and acceleration limits) → PID per joint + feedforward (the
hexapod: gravity compensation at the measured pose; the serial couches: their static load)
→ mechanics → measured joints, table-top pose, extension
angle φ. n independent couches are stepped at once (arrays of shape (n, 6)), so one
implementation serves the real-time node (n = 1) and vectorized batches.

What differs between couch kinds (their state, step, refresh, poses, static load) is their
mechanics (``couch_sim.plant.mechanics``): ``Plant`` keeps what every couch has (the
joints, the internal controller, the command delay, stop and e-stop) and delegates the rest.

Time is the step count: ``time_s`` = steps × ``step_s``, exactly; nothing reads a clock
and nothing is random, so the same commands give bit-identical outputs.

Integrator: semi-implicit (symplectic) Euler at 1 ms. Its stability limit for a mode of
angular frequency ω is ω·Δt < 2; the stiffest modes of the default parameters are the
position loops (about 30 rad/s), the extension joint (about 13 rad/s) and the friction
smoothing (rate below 500 1/s), all far inside it, and it neither adds nor removes energy
from the oscillating modes as explicit or implicit Euler would.
"""

from __future__ import annotations

import enum

import numpy as np
import numpy.typing as npt

from couch_kinematics.base import CouchKinematics
from couch_kinematics.errors import KinematicsError
from couch_kinematics.models import load_model
from couch_sim.errors import CommandError, PlantFault
from couch_sim.plant.kernels import ControllerParameters, ControllerState, JointArrays
from couch_sim.plant.mechanics import PARALLEL_FROM, Mechanics, make_mechanics
from couch_sim.plant.parameters import PlantParameters, default_parameters
from couch_sim.plant.pid import filter_coefficient
from couch_sim.plant.trajectory import braking_target


class PlantMode(enum.Enum):
    """What the couch's internal controller is doing."""

    RUNNING = 'running'  # following references
    STOPPED = 'stopped'  # controlled stop: decelerating or holding, references refused
    ESTOPPED = 'estopped'  # brakes on, references refused until reset


class Plant:
    """n simulated couches of one model, stepped together.

    Args:
        params: the couch's parameters.
        n: number of independent couches.
    """

    def __init__(self, params: PlantParameters, n: int = 1) -> None:
        self.params = params
        self.n = n
        self.kinematics: CouchKinematics = load_model(params.model, params.geometry)
        self.joint_names = self.kinematics.joint_names
        p, shape = params, (n, 6)
        #: The measured joints and drive forces (``joints`` … ``force`` are its arrays).
        self.joint_arrays = JointArrays(np.zeros(shape), np.zeros(shape), np.zeros(shape),
                                        np.zeros(shape))
        self.joints, self.joint_velocities, self.joint_accelerations, self.force = self.joint_arrays
        #: The trajectory generators' and PIDs' state.
        self.control = ControllerState(np.zeros(shape), np.zeros(shape), np.zeros(shape),
                                       np.zeros((n, 6, 3)))
        self.trajectory_position, self.trajectory_velocity = self.control.position, self.control.velocity
        self.controller = ControllerParameters(
            p.speed_limit, p.accel_limit, p.kp, p.ki, p.kd, p.kv, p.ka, p.force_limit,
            filter_coefficient(p.derivative_filter_s, p.step_s), p.step_s, p.synchronize,
            not p.integrate_while_moving)
        #: The couch kind's mechanics.
        self.mechanics: Mechanics = make_mechanics(self.kinematics, params, self.joint_arrays,
                                                   self.control, self.controller)
        self._delay = max(params.delay_steps, 0)
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self, joints: npt.ArrayLike | None = None) -> None:
        """Back to rest at ``joints`` (default home), time zero, mode RUNNING.

        Raises:
            PlantFault: the joints have no pose (the hexapod's refresh).
        """
        q = np.zeros((self.n, 6)) if joints is None else np.broadcast_to(
            np.asarray(joints, dtype=np.float64), (self.n, 6)).copy()
        for array in (self.joint_velocities, self.joint_accelerations, self.force,
                      self.trajectory_velocity, self.control.pid):
            array[...] = 0.0
        self.joints[...] = q
        self.trajectory_position[...] = q
        self.control.last_reference[...] = q
        self.mechanics.reset()
        self.steps = 0
        self.mode = PlantMode.RUNNING
        self._hold(q)

    def _hold(self, joints: np.ndarray) -> None:
        """Make ``joints`` the reference at once (bypassing the command delay)."""
        self.reference = joints.copy()
        self._queue = np.repeat(self.reference[None], self._delay + 1, axis=0)
        self._queue_index = 0

    @property
    def time_s(self) -> float:
        """Simulated time, s (steps × step_s)."""
        return self.steps * self.params.step_s

    @property
    def extension_angle_rad(self) -> np.ndarray:
        """The extension angle φ (n,), rad; zero for couches without an extension."""
        return self.mechanics.extension_angle_rad

    @property
    def extension_rate_rad_s(self) -> np.ndarray:
        """dφ/dt (n,), rad/s."""
        return self.mechanics.extension_rate_rad_s

    def platform_poses(self) -> np.ndarray:
        """The platforms' poses (n, 4, 4): forward kinematics of the measured joints.

        The pose of the joints as they are now, also between the hexapod's refreshes.

        Raises:
            PlantFault: the measured joints have no pose (the forward kinematics did not
                converge: the couch left its workspace), as a step would raise.
        """
        return self.mechanics.platform_poses()

    def table_top_poses(self) -> np.ndarray:
        """Poses (n, 4, 4) of the table top where the patient lies.

        For the hexapod this is the extension: the platform's pose turned by φ about the
        lateral axis through the hinge E. For the other couches it is the platform's.

        Raises:
            PlantFault: as ``platform_poses``.
        """
        return self.mechanics.table_top_poses()

    # ------------------------------------------------------------------ commands

    def _check_running(self) -> None:
        if self.mode is not PlantMode.RUNNING:
            msg = f'the couch is {self.mode.value}: references are refused until reset'
            raise CommandError(msg)

    def set_pose_reference(self, table_top2room: npt.ArrayLike) -> None:
        """Command platform poses: (4, 4) for every couch or (n, 4, 4).

        Raises:
            CommandError: when stopped or e-stopped, or for a pose the kinematics refuse
                (with the kinematics' own message); the reference then holds.
        """
        self._check_running()
        poses = np.asarray(table_top2room, dtype=np.float64)
        if poses.shape == (4, 4):
            poses = np.broadcast_to(poses, (self.n, 4, 4))
        try:
            if self.n == 1:
                joints = self.kinematics.inverse(poses[0])[None]
            else:
                joints = self.kinematics.inverse_batch(poses)
        except KinematicsError as err:
            raise CommandError(str(err)) from err
        self.reference = joints

    def set_joint_reference(self, joints: npt.ArrayLike) -> None:
        """Command joint positions: (6,) for every couch or (n, 6), m or rad.

        Raises:
            CommandError: when stopped or e-stopped, or for a wrong shape, a non-finite
                value or a joint out of its limits; the reference then holds.
        """
        self._check_running()
        q = np.asarray(joints, dtype=np.float64)
        if q.shape == (6,):
            q = np.broadcast_to(q, (self.n, 6))
        if q.shape != (self.n, 6):
            msg = f'joint reference: expected shape (6,) or ({self.n}, 6), got {q.shape}'
            raise CommandError(msg)
        try:
            for row in q:
                self.kinematics.check_joints(row)
        except KinematicsError as err:
            raise CommandError(str(err)) from err
        self.reference = q.copy()

    def stop(self) -> None:
        """Controlled stop: decelerate to rest within the acceleration limits and hold;
        refuse references until ``reset_mode``.

        It acts at once (it bypasses the command delay), braking as ``halt`` does.
        """
        if self.mode is PlantMode.ESTOPPED:
            return
        self._brake()
        self.mode = PlantMode.STOPPED

    def halt(self) -> None:
        """Decelerate to rest within the acceleration limits and hold, in the mode the couch
        is in: running, it still takes references (a later one is followed from the motion
        state it finds, within the limits). For a drive whose arm expired.

        It acts at once (it bypasses the command delay): the reference becomes the
        trajectory generator's braking target (``trajectory.braking_target``: each joint at
        its own limit, or, synchronized, all of one couch together on their path) at rest.
        """
        if self.mode is PlantMode.ESTOPPED:
            return
        self._brake()

    def _brake(self) -> None:
        p = self.params
        target = braking_target(self.trajectory_position, self.trajectory_velocity,
                                p.speed_limit, p.accel_limit, p.synchronize)
        # The reference is at rest there from now on, not moving from the last one to it.
        self.control.last_reference[...] = target
        self._hold(target)

    def estop(self) -> None:
        """Emergency stop: brakes on (all velocities zero now), hold; refuse references."""
        self.joint_velocities[...] = 0.0
        self.mechanics.brake()
        self._freeze_at(self.joints.copy())
        self.mode = PlantMode.ESTOPPED

    def reset_mode(self) -> None:
        """Leave STOPPED or ESTOPPED: accept references again.

        After an e-stop (the brakes stopped everything) the couch holds where it stands.
        After a stop (and when running) the internal controller keeps its state: the
        trajectory generator's position, velocity and reference, the braking target, so a
        couch still braking goes on braking to rest within the limits and holds there, and a
        reference commanded after the reset is followed from that motion state, within the
        limits. (Frozen at the measured joints at rest, the trajectory would stop the
        braking couch at once, by whatever the drives' forces give.)
        """
        if self.mode is PlantMode.ESTOPPED:
            self._freeze_at(self.joints.copy())
        self.mode = PlantMode.RUNNING

    def _freeze_at(self, here: np.ndarray) -> None:
        self.trajectory_position[...] = here
        self.trajectory_velocity[...] = 0.0
        self.control.last_reference[...] = here
        self.control.pid[...] = 0.0
        self._hold(here)

    # ------------------------------------------------------------------ stepping

    def step(self) -> None:
        """Advance all couches by exactly one step.

        Raises:
            PlantFault: the simulation left its valid range (the hexapod's refresh).
        """
        self.run(1)

    def run(self, steps: int) -> None:
        """Advance all couches by ``steps`` steps, in one compiled call.

        The same as ``steps`` calls of ``step``, to the bit: the reference does not change
        in between, and a fault stops the run at the faulting step.

        Raises:
            PlantFault: the simulation left its valid range (the hexapod's refresh); the
                plant is as the faulting step left it, as after ``step``: the ``steps``
                attribute counts the steps before that one.
        """
        if steps <= 0:
            return
        # Command delay: a ring of delay+1 slots; the slot after the one written is the
        # reference written delay steps ago. The compiled call takes the reference as it is
        # (C-contiguous float64), and the e-stop's brakes hold the couch (zero forces).
        reference = np.ascontiguousarray(self.reference, dtype=np.float64)
        result = self.mechanics.run(self._queue, self._queue_index, reference, steps,
                                    braked=self.mode is PlantMode.ESTOPPED)
        self._queue_index = result.slot
        self.steps += result.steps
        if result.fault:
            raise PlantFault(result.fault)


#: PlantParameters and default_parameters live in couch_sim.plant.parameters (no numba).
__all__ = ['PARALLEL_FROM', 'CommandError', 'Plant', 'PlantMode', 'PlantParameters',
           'default_parameters']
