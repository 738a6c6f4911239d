"""Couch mechanics per couch kind, behind one interface (``Mechanics``).

**Hexapod** (Jöhl et al., Fig. 2–3): a rigid platform (with the patient) on six massless
legs, driven by forces F along the sliding base joints. By virtual work the legs pass the
slider-side forces λ to the platform as the wrench Jᵀλ (J = du/dx, x = (t, ω) at the
platform origin), so with slider masses M_s, viscous and Coulomb friction f(u̇) and the
gravity wrench W_g:

    (M_p + Jᵀ·M_s·J)·ẍ = Jᵀ·(F - f(u̇)) + W_g + W_ext,      ü = J·ẍ

the platform and patient inertia reflected through the Jacobian (M_p is the spatial
inertia about the platform origin; the velocity-product terms J̇ẋ and ω×Iω are left out:
at the couch's 20 mm/s they are below 1e-6 of the others). The extension is hinged at E
on the platform's front end about the platform's X axis and held by a stiff spring-damper
with play: τ = k·dz(φ) + k0·φ + c·φ̇, dz the dead zone of half width play/2. The platform's
vertical acceleration at E swings it, and the platform feels the reaction:

    I_e·(φ̈ + α_x) = -τ - m_e·l_e·a_E,z,      W_ext = (0, 0, 0, +τ, 0, 0)

J, the mass matrix, the gravity wrench and the platform pose are refreshed every few
steps (``refresh_steps``) by Newton's forward kinematics from the last pose: over 4 ms the
couch moves less than 0.1 mm and J changes by less than 1e-4 of itself.

**Serial** (the PPS and the tilt-and-roll table): decoupled axes with their own mass or
inertia, friction and static load: m_j·ü_j = F_j - f_j(u̇_j) - G_j.

``HexapodMechanics`` and ``SerialMechanics`` (the PPS and the tilt-and-roll table) each own
their kind's state and parameters (as the kernels' records), step it, refresh it, and give
the platform and table-top poses of the measured joints; ``MECHANICS`` maps each couch
model to its kind, and ``make_mechanics`` builds one. The plant owns what every couch has
(the joints, the internal controller's state, the commands and the mode) and delegates the
rest. The steps themselves are compiled (``couch_sim.plant.kernels``): ``run`` takes any
number of them in one call, with the plant's command delay and e-stop.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from couch_kinematics.base import CouchKinematics
from couch_kinematics.errors import KinematicsError
from couch_kinematics.hexapod import Hexapod
from couch_sim.errors import ParameterError, PlantFault
from couch_sim.plant.kernels import (
    ControllerParameters,
    ControllerState,
    Drives,
    ExtensionParameters,
    Friction,
    HexapodBody,
    HexapodLegs,
    JointArrays,
    PlatformArrays,
    RefreshSchedule,
    SerialBody,
    hexapod_forward,
    hexapod_refresh,
    hexapod_run,
    hexapod_run_parallel,
    serial_run,
    specialize,
)
from couch_sim.plant.parameters import PlantParameters

#: The forward kinematics of the refresh and of a pose read stops below this residual, m, and
#: gives up (a fault) after this many Newton iterations.
REFRESH_TOLERANCE_M = 1e-12
REFRESH_MAX_ITERATIONS = 8
#: From this many couches on, the hexapod step runs on all cores.
PARALLEL_FROM = 16


class RunResult(NamedTuple):
    """What a mechanics ``run`` did."""

    steps: int  # the steps completed (a faulting step is not)
    slot: int  # the command delay's next slot
    fault: str  # why the faulting step failed, or '' (all steps completed)


@dataclass(frozen=True)
class Extension:
    """The platform–extension joint and the extension (hexapod only)."""

    joint_m: np.ndarray  # E in table-top coordinates (= iec_fixed at home), m
    mass_kg: float
    cg_distance_m: float  # from E toward +Y
    inertia_kg_m2: float  # about the hinge axis through E
    stiffness_n_m_rad: float
    residual_stiffness_n_m_rad: float
    damping_n_m_s_rad: float
    play_rad: float

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Extension:
        """From the ``extension`` section of a parameter file."""
        return cls(
            joint_m=np.asarray(data['joint_m'], dtype=np.float64),
            **{k: float(data[k]) for k in (
                'mass_kg', 'cg_distance_m', 'inertia_kg_m2', 'stiffness_n_m_rad',
                'residual_stiffness_n_m_rad', 'damping_n_m_s_rad', 'play_rad')},
        )

    def as_record(self) -> ExtensionParameters:
        """The kernels' record."""
        return ExtensionParameters(self.mass_kg, self.cg_distance_m, self.inertia_kg_m2,
                                   self.stiffness_n_m_rad, self.residual_stiffness_n_m_rad,
                                   self.damping_n_m_s_rad, self.play_rad)


@dataclass(frozen=True)
class RigidBody:
    """Platform plus patient as one body, in table-top coordinates."""

    mass_kg: float
    cg_m: np.ndarray
    inertia_kg_m2: np.ndarray  # about the CG

    @classmethod
    def from_dict(cls, mech: dict[str, Any]) -> RigidBody:
        """Platform and patient (a point mass) of the ``mechanics`` section, combined."""
        m_p, m_h = float(mech['platform_mass_kg']), float(mech['patient_mass_kg'])
        c_p = np.asarray(mech['platform_cg_m'], dtype=np.float64)
        c_h = np.asarray(mech['patient_cg_m'], dtype=np.float64)
        mass = m_p + m_h
        cg = (m_p * c_p + m_h * c_h) / mass
        inertia = np.asarray(mech['platform_inertia_kg_m2'], dtype=np.float64).copy()
        for m, c in ((m_p, c_p), (m_h, c_h)):
            d = c - cg
            inertia += m * (d @ d * np.eye(3) - np.outer(d, d))
        return cls(mass, cg, inertia)


class Mechanics(abc.ABC):
    """The mechanics of one couch kind for n couches: its state, its step and its poses.

    It shares the plant's records (the joints, the internal controller's state and
    parameters) and adds its kind's own state.

    Args:
        kinematics: the couch model.
        params: the plant's parameters (its ``mechanics`` section is the kind's).
        joints: the plant's measured joints and forces.
        control: the plant's trajectory generator and PID state.
        controller: the plant's controller parameters.

    Raises:
        KeyError, TypeError, ValueError: a missing or malformed parameter
            (``make_mechanics`` makes them a ParameterError).
    """

    def __init__(self, kinematics: CouchKinematics, params: PlantParameters, joints: JointArrays,
                 control: ControllerState, controller: ControllerParameters) -> None:
        self.kinematics = kinematics
        self.params = params
        self.joints = joints
        self.control = control
        self.controller = controller
        self.n = len(joints.position)
        #: The extension angle φ (n,), rad, and its rate, rad/s; zero without an extension.
        self.extension_angle_rad = np.zeros(self.n)
        self.extension_rate_rad_s = np.zeros(self.n)

    @abc.abstractmethod
    def reset(self) -> None:
        """At rest where the joints are (the plant has just put them there)."""

    @abc.abstractmethod
    def run(self, queue: np.ndarray, slot: int, reference: np.ndarray, steps: int,
            braked: bool = False) -> RunResult:
        """``steps`` steps in one compiled call, each with the plant's command delay.

        Each step writes ``reference`` (n, 6) into the ring ``queue`` (delay + 1, n, 6) at
        ``slot``, moves on to the next slot, and runs the internal controller toward the
        reference found there (written delay steps ago), then the mechanics (the joints'
        motion and the kind's own). ``braked`` (the e-stop): the steps zero the forces and
        move the ring on, nothing else. ``queue`` and ``reference`` are C-contiguous float64
        (the compiled call does not check them).

        Returns:
            The steps completed, the next slot and, if a step failed (the couch left its
            workspace), why: the state is then as that step left it, and the steps after it
            were not taken.
        """

    def step(self, references: np.ndarray) -> None:
        """One step: the internal controller toward ``references`` (n, 6), then the
        mechanics (the joints' motion and the kind's own), without a command delay.

        Raises:
            PlantFault: the couch left its workspace (as the step left it).
        """
        queue = np.ascontiguousarray(references, dtype=np.float64).reshape(1, self.n, 6)
        result = self.run(queue, 0, queue[0], 1)
        if result.fault:
            raise PlantFault(result.fault)

    def brake(self) -> None:
        """E-stop: the brakes hold the kind's own motion too (the plant stops the joints)."""
        self.extension_rate_rad_s[...] = 0.0

    @abc.abstractmethod
    def platform_poses(self) -> np.ndarray:
        """The platforms' poses (n, 4, 4): the forward kinematics of the joints as they are.

        Raises:
            PlantFault: the joints have no pose (the couch left its workspace).
        """

    def table_top_poses(self) -> np.ndarray:
        """Poses (n, 4, 4) of the table tops where the patient lies: the platforms', unless
        the kind carries the patient on something else.

        Raises:
            PlantFault: as ``platform_poses``.
        """
        return self.platform_poses()


class SerialMechanics(Mechanics):
    """Decoupled axes with their own mass or inertia, friction and static load (the PPS and
    the tilt-and-roll table); the static load is fed forward, and without
    ``integrate_while_moving`` the integrators hold while their joint moves."""

    def __init__(self, kinematics: CouchKinematics, params: PlantParameters, joints: JointArrays,
                 control: ControllerState, controller: ControllerParameters) -> None:
        super().__init__(kinematics, params, joints, control, controller)
        mech = params.mechanics
        self.friction = Friction(
            np.asarray(mech['viscous_friction'], dtype=np.float64),
            np.asarray(mech['coulomb_friction'], dtype=np.float64),
            float(mech['coulomb_velocity']),
        )
        static_load = np.asarray(mech['static_load'], dtype=np.float64)
        self.body = SerialBody(np.asarray(mech['mass'], dtype=np.float64), static_load,
                               np.tile(static_load, (self.n, 1)))
        self._run_args = (joints, control, controller, self.friction, self.body)
        self._run = specialize(serial_run, np.zeros((1, self.n, 6)), 0, np.zeros((self.n, 6)),
                               0, False, *self._run_args)

    def reset(self) -> None:
        """Nothing of its own to reset."""

    def run(self, queue: np.ndarray, slot: int, reference: np.ndarray, steps: int,
            braked: bool = False) -> RunResult:
        slot = self._run(queue, slot, reference, steps, braked, *self._run_args)
        return RunResult(max(steps, 0), slot, '')

    def platform_poses(self) -> np.ndarray:
        try:
            return np.stack([self.kinematics.forward(q) for q in self.joints.position])
        except KinematicsError as err:
            msg = f'forward kinematics of the measured joints failed: {err}'
            raise PlantFault(msg) from err


class HexapodMechanics(Mechanics):
    """The rigid platform on six legs, with sliders, friction, gravity and the extension on
    its joint with play; gravity is compensated at the measured pose.

    Every ``refresh_steps`` steps the refresh updates the pose, Jacobian, inverse mass
    matrix, gravity wrench, hinge and gravity compensation from the joints. Its arrays are
    the kernels' records: ``platform`` (``PlatformArrays``), ``legs`` (``HexapodLegs``, the
    kinematics' geometry), ``body`` (``HexapodBody``), ``extension_parameters`` and
    ``drives`` (``Drives``: rigid unless the parameters give a leg's drive a stiffness; then
    each reset seats the motors against the gravity compensation).
    """

    def __init__(self, kinematics: CouchKinematics, params: PlantParameters, joints: JointArrays,
                 control: ControllerState, controller: ControllerParameters) -> None:
        super().__init__(kinematics, params, joints, control, controller)
        if not isinstance(kinematics, Hexapod):
            msg = f'hexapod mechanics need the hexapod kinematics, got {kinematics.model}'
            raise TypeError(msg)
        n, mech = self.n, params.mechanics
        # One value for all legs, or one per leg (legs 1 and 4 at the ends slide laterally
        # on their own guides and may differ from the others).
        def per_leg(v: npt.ArrayLike) -> np.ndarray:
            return np.broadcast_to(np.asarray(v, dtype=np.float64), (6,)).copy()

        self.friction = Friction(per_leg(mech['viscous_friction_n_s_m']),
                                 per_leg(mech['coulomb_friction_n']),
                                 float(mech['coulomb_velocity_m_s']))
        self.drives = drives_from_dict(mech, n)
        self.extension = Extension.from_dict(params.extension)
        self.extension_parameters = self.extension.as_record()
        body = RigidBody.from_dict(mech)
        self.platform = PlatformArrays(
            rotation=np.tile(np.eye(3), (n, 1, 1)), translation=np.zeros((n, 3)),
            twist=np.zeros((n, 6)), acceleration=np.zeros((n, 6)),
            jacobian=np.zeros((n, 6, 6)), mass_inverse=np.zeros((n, 6, 6)),
            gravity_wrench=np.zeros((n, 6)), hinge=np.zeros((n, 3)),
            feedforward=np.zeros((n, 6)), phi=self.extension_angle_rad,
            phi_dot=self.extension_rate_rad_s)
        self.legs = HexapodLegs(*(np.ascontiguousarray(a, dtype=np.float64) for a in (
            kinematics.platform_joints_m, kinematics.base_joints_m, kinematics.slide_directions,
            kinematics.leg_lengths_sq_m2, kinematics.branch_signs)))
        self.body = HexapodBody(body.mass_kg, np.ascontiguousarray(body.cg_m),
                                np.ascontiguousarray(body.inertia_kg_m2),
                                float(mech['slider_mass_kg']), float(mech['gravity_m_s2']),
                                np.ascontiguousarray(self.extension.joint_m))
        # Working memory of the step, one slice per couch (couches may step in parallel).
        self._scratch = np.zeros((n, 4, 6))
        schedule = RefreshSchedule(params.refresh_steps, params.refresh_steps * params.step_s,
                                   REFRESH_TOLERANCE_M, REFRESH_MAX_ITERATIONS)
        self._run_args = (joints, control, self.platform, controller, self.friction,
                          self.extension_parameters, self.drives, self._scratch, self.legs,
                          self.body, schedule)
        kernel = hexapod_run_parallel if n >= PARALLEL_FROM else hexapod_run
        self._run = specialize(kernel, np.zeros((1, n, 6)), 0, np.zeros((n, 6)), 0, False, 0,
                               *self._run_args)
        self._refresh = specialize(hexapod_refresh, np.zeros((n, 6)), self.platform, self.legs,
                                   self.body, 0.0, REFRESH_TOLERANCE_M, REFRESH_MAX_ITERATIONS)
        self._forward = specialize(hexapod_forward, np.zeros((n, 6)), np.zeros((n, 3, 3)),
                                   np.zeros((n, 3)), self.legs, REFRESH_TOLERANCE_M,
                                   REFRESH_MAX_ITERATIONS)
        self._countdown = params.refresh_steps

    def reset(self) -> None:
        """At rest at the joints: the platform still, its pose refreshed from home."""
        platform = self.platform
        for array in (platform.twist, platform.acceleration, platform.phi, platform.phi_dot):
            array[...] = 0.0
        platform.rotation[...] = np.eye(3)
        platform.translation[...] = 0.0
        self.refresh()
        self._countdown = self.params.refresh_steps
        self._seat_drives()

    def _seat_drives(self) -> None:
        """The motors at rest where they hold the sliders against the gravity compensation:
        across the play on the side it pushes, by the transmission's deflection further."""
        d = self.drives
        load = self.platform.feedforward
        stiff = d.stiffness > 0.0
        offset = np.where(stiff, np.sign(load) * 0.5 * d.play
                          + load / np.where(stiff, d.stiffness, 1.0), 0.0)
        d.position[...] = self.joints.position + offset
        d.velocity[...] = 0.0

    def brake(self) -> None:
        """E-stop: the brakes hold the extension and the motors too."""
        super().brake()
        self.drives.velocity[...] = 0.0

    def run(self, queue: np.ndarray, slot: int, reference: np.ndarray, steps: int,
            braked: bool = False) -> RunResult:
        """As ``Mechanics.run``; every ``refresh_steps`` steps (not counting braked ones), the
        refresh (gravity compensation at the measured pose), which fails as ``refresh``."""
        done, slot, self._countdown, worst = self._run(queue, slot, reference, steps, braked,
                                                       self._countdown, *self._run_args)
        fault = '' if done >= steps else self._diverged(worst)
        return RunResult(done, slot, fault)

    def refresh(self, elapsed_s: float = 0.0) -> None:
        """Update pose, Jacobian, mass matrix, gravity wrench, hinge and gravity compensation
        from the joints, by Newton from the last pose moved on by the twist over ``elapsed_s``.

        Raises:
            PlantFault: the forward kinematics did not converge (the couch left its
                workspace).
        """
        worst = self._refresh(self.joints.position, self.platform, self.legs, self.body,
                              float(elapsed_s), REFRESH_TOLERANCE_M, REFRESH_MAX_ITERATIONS)
        if not worst <= REFRESH_TOLERANCE_M:
            raise PlantFault(self._diverged(worst))

    @staticmethod
    def _diverged(worst: float) -> str:
        return f'forward kinematics of the measured joints diverged (residual {worst:.3g} m)'

    def forward(self, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The platform poses of ``joints`` (n, 6), by Newton from the last refresh's poses.

        The joints move less than 0.1 mm between refreshes, so this takes one or two
        iterations; the state is left as it is.

        Returns:
            Rotations (n, 3, 3) and translations (n, 3), m.

        Raises:
            PlantFault: a residual still above ``REFRESH_TOLERANCE_M`` after
                ``REFRESH_MAX_ITERATIONS`` (the joints have no pose: the couch left its
                workspace), as the refresh would raise.
        """
        rotation, translation = self.platform.rotation.copy(), self.platform.translation.copy()
        # The specialized kernel takes exactly (n, 6) C-contiguous float64 joints.
        q = np.ascontiguousarray(joints, dtype=np.float64).reshape(self.n, 6)
        worst = self._forward(q, rotation, translation, self.legs, REFRESH_TOLERANCE_M,
                              REFRESH_MAX_ITERATIONS)
        if not worst <= REFRESH_TOLERANCE_M:
            msg = (f'forward kinematics of the measured joints did not converge (residual '
                   f'{worst:.3g} m, tolerance {REFRESH_TOLERANCE_M:g} m)')
            raise PlantFault(msg)
        return rotation, translation

    def platform_poses(self) -> np.ndarray:
        """The platforms' poses (n, 4, 4) of the joints as they are, also between refreshes.

        Raises:
            PlantFault: as ``forward``.
        """
        rotation, translation = self.forward(self.joints.position)
        poses = np.zeros((self.n, 4, 4))
        poses[:, :3, :3] = rotation
        poses[:, :3, 3] = translation
        poses[:, 3, 3] = 1.0
        return poses

    def table_top_poses(self) -> np.ndarray:
        """The extensions' poses (n, 4, 4): each platform's turned by φ about the lateral
        axis through the hinge E.

        Raises:
            PlantFault: as ``forward``.
        """
        poses = self.platform_poses()
        for i in range(self.n):
            poses[i] = self.on_extension(poses[i], float(self.extension_angle_rad[i]))
        return poses

    def on_extension(self, platform2room: np.ndarray, phi_rad: float) -> np.ndarray:
        """The extension's pose for a platform pose and extension angle φ."""
        c, s = np.cos(phi_rad), np.sin(phi_rad)
        tilt = np.eye(4)
        tilt[1:3, 1:3] = [[c, -s], [s, c]]
        hinge = self.extension.joint_m
        tilt[:3, 3] = hinge - tilt[:3, :3] @ hinge
        return platform2room @ tilt


def drives_from_dict(mech: dict[str, Any], n: int) -> Drives:
    """The leg drives of a hexapod's ``mechanics`` section, at rest (``Drives``).

    ``drive_stiffness_n_m`` (default 0: rigid drives, the plant without them),
    ``drive_damping_n_s_m``, ``drive_play_m`` (full width) and ``motor_mass_kg``, each one
    value or one per leg.

    Raises:
        ValueError: a negative or non-finite value, or a leg with a stiff drive and no
            motor mass.
    """
    def per_leg(key: str, default: float) -> np.ndarray:
        return np.broadcast_to(np.asarray(mech.get(key, default), dtype=np.float64),
                               (6,)).copy()

    stiffness = per_leg('drive_stiffness_n_m', 0.0)
    damping = per_leg('drive_damping_n_s_m', 0.0)
    play = per_leg('drive_play_m', 0.0)
    motor_mass = per_leg('motor_mass_kg', 0.0)
    for key, values in (('drive_stiffness_n_m', stiffness), ('drive_damping_n_s_m', damping),
                        ('drive_play_m', play), ('motor_mass_kg', motor_mass)):
        if not (np.isfinite(values).all() and (values >= 0.0).all()):
            msg = f'{key} = {values.tolist()} (expected finite >= 0)'
            raise ValueError(msg)
    massless = (stiffness > 0.0) & (motor_mass <= 0.0)
    if massless.any():
        msg = (f'motor_mass_kg = {motor_mass.tolist()}: legs '
               f'{(np.flatnonzero(massless) + 1).tolist()} have a drive of finite stiffness '
               'and need a motor mass > 0')
        raise ValueError(msg)
    return Drives(stiffness, damping, play, motor_mass, np.zeros((n, 6)), np.zeros((n, 6)))


#: The mechanics of each couch model (tilt-and-roll table and PPS share the serial one).
MECHANICS: dict[str, type[Mechanics]] = {
    'hexapod': HexapodMechanics,
    'pps': SerialMechanics,
    'tilt_roll': SerialMechanics,
}


def make_mechanics(kinematics: CouchKinematics, params: PlantParameters, joints: JointArrays,
                   control: ControllerState, controller: ControllerParameters) -> Mechanics:
    """The mechanics of ``params.model`` (see ``Mechanics`` for the arguments).

    Raises:
        ParameterError: a model without mechanics, or a missing or malformed parameter.
    """
    origin = params.source or 'plant parameters'
    try:
        kind = MECHANICS[params.model]
    except KeyError as err:
        msg = f'{origin}: no mechanics for model {params.model!r} (known: {", ".join(MECHANICS)})'
        raise ParameterError(msg) from err
    try:
        return kind(kinematics, params, joints, control, controller)
    except (KeyError, TypeError, ValueError) as err:
        msg = f'{origin}: missing or malformed mechanics {err}'
        raise ParameterError(msg) from err


__all__ = ['MECHANICS', 'PARALLEL_FROM', 'REFRESH_MAX_ITERATIONS', 'REFRESH_TOLERANCE_M',
           'Extension', 'HexapodMechanics', 'Mechanics', 'RigidBody', 'RunResult',
           'SerialMechanics', 'drives_from_dict', 'make_mechanics']
