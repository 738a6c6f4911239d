"""The simulated couch: internal controller and mechanics, stepped at a fixed 1 ms.

Signal flow (Jöhl et al., Fig. 2 and 4): table-top pose reference (or joint setpoint) →
command transport delay → reference conversion (inverse kinematics) → trajectory
generator (per-joint speed and acceleration limits) → PID per joint + feedforward (the
hexapod: gravity compensation at the measured pose; the serial couches: their static load)
→ mechanics → measured joints, table-top pose, extension
angle φ. n independent couches are stepped at once (arrays of shape (n, 6)), so one
implementation serves the real-time node (n = 1) and vectorized batches.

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
from typing import Any

import numpy as np
import numpy.typing as npt

from couch_kinematics.base import CouchKinematics
from couch_kinematics.errors import KinematicsError
from couch_kinematics.hexapod import Hexapod
from couch_kinematics.models import load_model
from couch_sim.errors import CommandError, ParameterError, PlantFault
from couch_sim.plant.kernels import (
    ControllerParameters,
    ControllerState,
    JointArrays,
    SerialBody,
    hexapod_step,
    hexapod_step_parallel,
    serial_step,
    specialize,
)
from couch_sim.plant.mechanics import Extension, Friction, HexapodState, RigidBody
from couch_sim.plant.parameters import PlantParameters, default_parameters
from couch_sim.plant.pid import filter_coefficient

#: From this many couches on, the hexapod step runs on all cores.
PARALLEL_FROM = 16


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
        self.is_hexapod = isinstance(self.kinematics, Hexapod)
        p, mech = params, params.mechanics
        shape = (n, 6)
        self.joint_arrays = JointArrays(np.zeros(shape), np.zeros(shape), np.zeros(shape),
                                        np.zeros(shape))
        self.joints, self.joint_velocities, self.joint_accelerations, self.force = self.joint_arrays
        self.control = ControllerState(np.zeros(shape), np.zeros(shape), np.zeros(shape),
                                       np.zeros((n, 6, 3)))
        self.trajectory_position, self.trajectory_velocity = self.control[:2]
        self.controller = ControllerParameters(
            p.speed_limit, p.accel_limit, p.kp, p.ki, p.kd, p.kv, p.ka, p.force_limit,
            filter_coefficient(p.derivative_filter_s, p.step_s), p.step_s, p.synchronize,
            not p.integrate_while_moving)
        try:
            if self.is_hexapod:
                # One value for all legs, or one per leg (legs 1 and 4 at the ends slide
                # laterally on their own guides and may differ from the others).
                per_leg = lambda v: np.broadcast_to(np.asarray(v, dtype=np.float64), (6,)).copy()  # noqa: E731
                self.friction = Friction(
                    per_leg(mech['viscous_friction_n_s_m']),
                    per_leg(mech['coulomb_friction_n']),
                    float(mech['coulomb_velocity_m_s']),
                )
                self.extension = Extension.from_dict(params.extension)
                self.hexapod = HexapodState(
                    self.kinematics, n, RigidBody.from_dict(mech),  # type: ignore[arg-type]
                    float(mech['slider_mass_kg']), float(mech['gravity_m_s2']), self.extension)
                platform = self.hexapod.platform
                self.extension_angle_rad, self.extension_rate_rad_s = platform.phi, platform.phi_dot
                self.platform_acceleration = platform.acceleration
                self.extension_parameters = self.extension.as_record()
            else:
                self.friction = Friction(
                    np.asarray(mech['viscous_friction'], dtype=np.float64),
                    np.asarray(mech['coulomb_friction'], dtype=np.float64),
                    float(mech['coulomb_velocity']),
                )
                self.joint_mass = np.asarray(mech['mass'], dtype=np.float64)
                self.static_load = np.asarray(mech['static_load'], dtype=np.float64)
                self.body = SerialBody(self.joint_mass, self.static_load,
                                       np.tile(self.static_load, (n, 1)))
                self.extension_angle_rad, self.extension_rate_rad_s = np.zeros(n), np.zeros(n)
                self.platform_acceleration = np.zeros(shape)
        except (KeyError, TypeError, ValueError) as err:
            msg = f'{params.source or "plant parameters"}: missing or malformed mechanics {err}'
            raise ParameterError(msg) from err
        self._scratch = np.zeros((n, 4, 6))
        self._delay = max(params.delay_steps, 0)
        self.reset()
        references = self._queue[0]
        step: Any
        if self.is_hexapod:
            step = hexapod_step_parallel if self.n >= PARALLEL_FROM else hexapod_step
            self._step_args: tuple[object, ...] = (
                self.joint_arrays, self.control, self.hexapod.platform, self.controller,
                self.friction, self.extension_parameters, self._scratch)
        else:
            step = serial_step
            self._step_args = (self.joint_arrays, self.control, self.controller, self.friction,
                               self.body)
        self._step = specialize(step, references, *self._step_args)

    # ------------------------------------------------------------------ state

    def reset(self, joints: npt.ArrayLike | None = None) -> None:
        """Back to rest at ``joints`` (default home), time zero, mode RUNNING."""
        q = np.zeros((self.n, 6)) if joints is None else np.broadcast_to(
            np.asarray(joints, dtype=np.float64), (self.n, 6)).copy()
        for array in (self.joint_velocities, self.joint_accelerations, self.force,
                      self.trajectory_velocity, self.control.pid, self.extension_angle_rad,
                      self.extension_rate_rad_s, self.platform_acceleration):
            array[...] = 0.0
        self.joints[...] = q
        self.trajectory_position[...] = q
        self.control.last_reference[...] = q
        if self.is_hexapod:
            self.hexapod.home()
            self.hexapod.refresh(self.joints)
            self._countdown = self.params.refresh_steps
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

    def platform_poses(self) -> np.ndarray:
        """The platforms' poses (n, 4, 4): forward kinematics of the measured joints.

        The pose of the joints as they are now, also between the hexapod's refreshes.

        Raises:
            PlantFault: the measured joints have no pose (the forward kinematics did not
                converge: the couch left its workspace), as a step would raise.
        """
        if self.is_hexapod:
            rotation, translation = self.hexapod.forward(self.joints)
            poses = np.zeros((self.n, 4, 4))
            poses[:, :3, :3] = rotation
            poses[:, :3, 3] = translation
            poses[:, 3, 3] = 1.0
            return poses
        try:
            return np.stack([self.kinematics.forward(q) for q in self.joints])
        except KinematicsError as err:
            msg = f'forward kinematics of the measured joints failed: {err}'
            raise PlantFault(msg) from err

    def table_top_poses(self) -> np.ndarray:
        """Poses (n, 4, 4) of the table top where the patient lies.

        For the hexapod this is the extension: the platform's pose turned by φ about the
        lateral axis through the hinge E. For the other couches it is the platform's.

        Raises:
            PlantFault: as ``platform_poses``.
        """
        poses = self.platform_poses()
        if self.is_hexapod:
            for i in range(self.n):
                poses[i] = self.on_extension(poses[i], float(self.extension_angle_rad[i]))
        return poses

    def on_extension(self, platform2room: np.ndarray, phi_rad: float) -> np.ndarray:
        """The extension's pose for a platform pose and extension angle φ (hexapod)."""
        c, s = np.cos(phi_rad), np.sin(phi_rad)
        tilt = np.eye(4)
        tilt[1:3, 1:3] = [[c, -s], [s, c]]
        hinge = self.extension.joint_m
        tilt[:3, 3] = hinge - tilt[:3, :3] @ hinge
        return platform2room @ tilt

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
            elif self.is_hexapod:
                joints = self.kinematics.inverse_batch(poses)  # type: ignore[attr-defined]
            else:
                joints = np.stack([self.kinematics.inverse(p) for p in poses])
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
        """Controlled stop: decelerate at the acceleration limits and hold; refuse references.

        It acts at once (it bypasses the command delay).
        """
        if self.mode is PlantMode.ESTOPPED:
            return
        v = self.trajectory_velocity
        braking = np.sign(v) * v * v / (2.0 * self.params.accel_limit)
        self._hold(self.trajectory_position + braking)
        self.mode = PlantMode.STOPPED

    def estop(self) -> None:
        """Emergency stop: brakes on (all velocities zero now), hold; refuse references."""
        self.joint_velocities[...] = 0.0
        self.extension_rate_rad_s[...] = 0.0
        self._freeze_at(self.joints.copy())
        self.mode = PlantMode.ESTOPPED

    def reset_mode(self) -> None:
        """Leave STOPPED or ESTOPPED: hold where the couch is, accept references again."""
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
        """Advance all couches by exactly one step."""
        # Command delay: a ring of delay+1 slots; the slot after the one written is the
        # reference written delay steps ago.
        slot = self._queue_index
        self._queue[slot] = self.reference
        slot = (slot + 1) % len(self._queue)
        self._queue_index = slot
        delayed = self._queue[slot]
        p = self.params
        if self.mode is PlantMode.ESTOPPED:
            self.force[...] = 0.0  # brakes hold the couch
        else:
            self._step(delayed, *self._step_args)
            if self.is_hexapod:
                # Gravity compensation at the measured pose, kept current by the refresh.
                self._countdown -= 1
                if self._countdown <= 0:
                    self.hexapod.refresh(self.joints, p.refresh_steps * p.step_s)
                    self._countdown = p.refresh_steps
        self.steps += 1

    def run(self, steps: int) -> None:
        """Advance by ``steps`` steps."""
        for _ in range(steps):
            self.step()


#: PlantParameters and default_parameters live in couch_sim.plant.parameters (no numba).
__all__ = ['PARALLEL_FROM', 'CommandError', 'Plant', 'PlantMode', 'PlantParameters',
           'default_parameters']
