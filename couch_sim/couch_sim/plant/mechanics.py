"""Couch mechanics in joint space: the model, its parameters, and the hexapod's refresh.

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

The step itself is compiled (``couch_sim.plant.kernels``); this module holds what it works on.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from couch_kinematics.hexapod import Hexapod
from couch_sim.errors import PlantFault
from couch_sim.plant.kernels import (
    ExtensionParameters,
    Friction,
    HexapodBody,
    HexapodLegs,
    PlatformArrays,
    hexapod_forward,
    hexapod_refresh,
    specialize,
)

#: The forward kinematics of the refresh and of a pose read stops below this residual, m, and
#: gives up (a fault) after this many Newton iterations.
REFRESH_TOLERANCE_M = 1e-12
REFRESH_MAX_ITERATIONS = 8

__all__ = ['REFRESH_MAX_ITERATIONS', 'REFRESH_TOLERANCE_M', 'Extension', 'Friction',
           'HexapodState', 'RigidBody']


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


class HexapodState:
    """Pose, Jacobian, inverse mass matrix, gravity wrench and hinge of n hexapods.

    The arrays are those of the kernels' records: ``platform`` (``PlatformArrays``),
    ``legs`` (``HexapodLegs``, the kinematics' geometry) and ``body`` (``HexapodBody``).
    """

    def __init__(self, kinematics: Hexapod, n: int, body: RigidBody, slider_mass_kg: float,
                 gravity_m_s2: float, extension: Extension) -> None:
        self.kinematics = kinematics
        self.extension = extension
        self.platform = PlatformArrays(
            rotation=np.tile(np.eye(3), (n, 1, 1)), translation=np.zeros((n, 3)),
            twist=np.zeros((n, 6)), acceleration=np.zeros((n, 6)),
            jacobian=np.zeros((n, 6, 6)), mass_inverse=np.zeros((n, 6, 6)),
            gravity_wrench=np.zeros((n, 6)), hinge=np.zeros((n, 3)),
            feedforward=np.zeros((n, 6)), phi=np.zeros(n), phi_dot=np.zeros(n))
        self.legs = HexapodLegs(*(np.ascontiguousarray(a, dtype=np.float64) for a in (
            kinematics.platform_joints_m, kinematics.base_joints_m, kinematics.slide_directions,
            kinematics.leg_lengths_sq_m2, kinematics.branch_signs)))
        self.body = HexapodBody(body.mass_kg, np.ascontiguousarray(body.cg_m),
                                np.ascontiguousarray(body.inertia_kg_m2), slider_mass_kg,
                                gravity_m_s2, np.ascontiguousarray(extension.joint_m))
        self.rotation, self.translation = self.platform.rotation, self.platform.translation
        self.twist = self.platform.twist  # platform velocity (ṫ, ω), integrated by the step
        self.n = n
        self._refresh = specialize(hexapod_refresh, np.zeros((n, 6)), self.platform, self.legs,
                                   self.body, 0.0, REFRESH_TOLERANCE_M, REFRESH_MAX_ITERATIONS)
        self._forward = specialize(hexapod_forward, np.zeros((n, 6)), self.rotation.copy(),
                                   self.translation.copy(), self.legs, REFRESH_TOLERANCE_M,
                                   REFRESH_MAX_ITERATIONS)

    def home(self) -> None:
        """Back to the zero pose (before a refresh from home joints)."""
        self.rotation[...] = np.eye(3)
        self.translation[...] = 0.0
        self.twist[...] = 0.0

    def refresh(self, joints: np.ndarray, elapsed_s: float = 0.0) -> None:
        """Update everything from the joints, by Newton from the predicted pose.

        Args:
            joints: the measured joints (n, 6).
            elapsed_s: time since the last refresh, to predict the pose from the twist.

        Raises:
            PlantFault: the forward kinematics did not converge (the couch left its
                workspace).
        """
        worst = self._refresh(_joints(joints, self.n), self.platform, self.legs, self.body,
                              float(elapsed_s), REFRESH_TOLERANCE_M, REFRESH_MAX_ITERATIONS)
        if not worst <= REFRESH_TOLERANCE_M:
            msg = f'forward kinematics of the measured joints diverged (residual {worst:.3g} m)'
            raise PlantFault(msg)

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
        rotation, translation = self.rotation.copy(), self.translation.copy()
        worst = self._forward(_joints(joints, self.n), rotation, translation, self.legs,
                              REFRESH_TOLERANCE_M, REFRESH_MAX_ITERATIONS)
        if not worst <= REFRESH_TOLERANCE_M:
            msg = (f'forward kinematics of the measured joints did not converge (residual '
                   f'{worst:.3g} m, tolerance {REFRESH_TOLERANCE_M:g} m)')
            raise PlantFault(msg)
        return rotation, translation


def _joints(joints: np.ndarray, n: int) -> np.ndarray:
    """``joints`` as the (n, 6) C-contiguous float64 array that the specialized kernels take."""
    return np.ascontiguousarray(joints, dtype=np.float64).reshape(n, 6)
