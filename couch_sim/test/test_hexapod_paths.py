"""The hexapod's geometry, written three times, agrees over its whole workspace.

The leg solution (IK), the Jacobian du/dx, the rotation update and Newton's forward
kinematics exist on Python floats (``Hexapod.inverse``, ``jacobian``, ``forward``), batched
in numpy (``solve_batch``, ``jacobian_batch``, ``forward_batch``) and compiled for the plant
(``couch_sim.plant.kernels``: ``_legs``, ``_rotate``, ``hexapod_refresh``,
``hexapod_forward``), because couch_kinematics stays numpy/scipy only and the plant needs
them inside its compiled loop.
This is the proof that they are one function: over 500 seeded random poses in the box of
±50 mm and ±3° and its 64 corners, every path agrees with the others, and with the pose the
joints were computed from, to ``TOLERANCE`` (m for slider positions and translations, rad
for rotations, and each Jacobian entry's own unit, m/m or m/rad).

Worst disagreements measured (seed 15, x86_64): IK 1.0e-15 m (batch against floats;
compiled and floats are bit-identical), Jacobian 3.1e-16 (batch against floats), rotation
update 2.2e-16 (scipy against the hand-written Rodrigues; floats and compiled bit-identical),
FK 2.5e-15 m and 3.7e-15 rad (the batch against Hexapod.forward), the refresh of a moving
plant 7.5e-15 m and 2.2e-15 rad, the compiled linear solves 1.3e-15 of the solution.
Newton's forward kinematics stops once max |u(x) - u| < 1e-12 m; until every path also
applied the correction from that last residual, the poses were only within J⁻¹·1e-12 of the
answer and of each other: up to 2.1e-12 m and 4.1e-12 rad, and 1.9e-12 rad in the plant.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from couch_kinematics.hexapod import Hexapod
from couch_kinematics.hexapod import _rotate as rotate_floats
from couch_kinematics.poses import pose_from_correction
from couch_sim.plant.core import Plant
from couch_sim.plant.kernels import _legs, _resolve6, _solve6
from couch_sim.plant.kernels import _rotate as rotate_compiled
from couch_sim.plant.mechanics import HexapodMechanics
from couch_sim.plant.parameters import default_parameters

SEED = 15
RANDOM_POSES = 500
TRANSLATION_M = 0.05
ROTATION_RAD = np.radians(3.0)
TOLERANCE = 1e-12
HEXAPOD = Hexapod()


class Workspace(NamedTuple):
    """Poses in the box and their joints (the float path's IK)."""

    poses: np.ndarray  # (n, 4, 4)
    rotation: np.ndarray  # (n, 3, 3)
    translation: np.ndarray  # (n, 3), m
    joints: np.ndarray  # (n, 6), m


@pytest.fixture(scope='module')
def workspace() -> Workspace:
    rng = np.random.default_rng(SEED)
    translations = rng.uniform(-TRANSLATION_M, TRANSLATION_M, (RANDOM_POSES, 3))
    angles = rng.uniform(-ROTATION_RAD, ROTATION_RAD, (RANDOM_POSES, 3))
    corners = np.array(list(itertools.product((-1.0, 1.0), repeat=6)))
    translations = np.concatenate([translations, corners[:, :3] * TRANSLATION_M])
    angles = np.concatenate([angles, corners[:, 3:] * ROTATION_RAD])
    poses = np.stack([pose_from_correction(t, a) for t, a in zip(translations, angles)])
    joints = np.stack([HEXAPOD.inverse(pose) for pose in poses])
    return Workspace(poses, poses[:, :3, :3].copy(), poses[:, :3, 3].copy(), joints)


def hexapod_mechanics(plant: Plant) -> HexapodMechanics:
    assert isinstance(plant.mechanics, HexapodMechanics)
    return plant.mechanics


def compiled_legs(rotation: np.ndarray, translation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The plant's compiled leg solution and Jacobian at n poses."""
    legs = hexapod_mechanics(Plant(default_parameters())).legs
    u, jacobian = np.empty((len(rotation), 6)), np.empty((len(rotation), 6, 6))
    for k in range(len(rotation)):
        _legs(rotation[k], translation[k], legs, u[k], jacobian[k])
    return u, jacobian


def compiled_forward(joints: np.ndarray, rotation: np.ndarray, translation: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The plant's refresh (compiled Newton) from seed poses, at rest."""
    plant = Plant(default_parameters(), n=len(joints))
    plant.joints[...] = joints
    platform = hexapod_mechanics(plant).platform
    platform.rotation[...] = rotation
    platform.translation[...] = translation
    platform.twist[...] = 0.0
    hexapod_mechanics(plant).refresh()
    return platform.rotation.copy(), platform.translation.copy()


def compiled_pose_read(joints: np.ndarray) -> np.ndarray:
    """``Plant.platform_poses`` (compiled Newton from the last refresh's pose, home here)."""
    plant = Plant(default_parameters(), n=len(joints))
    plant.joints[...] = joints
    return plant.platform_poses()


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle of the rotation from each a to each b (n, 3, 3), rad."""
    return Rotation.from_matrix(np.einsum('nji,njk->nik', a, b)).magnitude()


def assert_agree(what: str, a: np.ndarray, b: np.ndarray, tolerance: float = TOLERANCE) -> None:
    worst = float(np.abs(a - b).max())
    assert worst <= tolerance, f'{what}: they differ by up to {worst:.3g} (at most {tolerance:g})'


def seeds_near(workspace: Workspace, offset: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seed poses ``offset`` m and rad (per axis, at most) from the workspace's."""
    rng = np.random.default_rng(seed)
    n = len(workspace.poses)
    turn = Rotation.from_rotvec(rng.uniform(-offset, offset, (n, 3))).as_matrix()
    return turn @ workspace.rotation, workspace.translation + rng.uniform(-offset, offset, (n, 3))


def test_leg_solutions_agree(workspace: Workspace) -> None:
    batch, disc = HEXAPOD.solve_batch(workspace.rotation, workspace.translation)
    compiled, _ = compiled_legs(workspace.rotation, workspace.translation)
    assert (disc > 0.0).all()
    assert_agree('IK, floats and batch (m)', workspace.joints, batch)
    assert_agree('IK, floats and compiled (m)', workspace.joints, compiled)
    assert_agree('IK, batch and inverse_batch (m)', batch, HEXAPOD.inverse_batch(workspace.poses), 0.0)


def test_jacobians_agree(workspace: Workspace) -> None:
    floats = np.stack([HEXAPOD.jacobian(pose) for pose in workspace.poses])
    batch = HEXAPOD.jacobian_batch(workspace.rotation, workspace.translation, workspace.joints)
    _, compiled = compiled_legs(workspace.rotation, workspace.translation)
    for columns, unit in ((slice(0, 3), 'm/m'), (slice(3, 6), 'm/rad')):
        assert_agree(f'du/dx, floats and batch ({unit})', floats[..., columns], batch[..., columns])
        assert_agree(f'du/dx, floats and compiled ({unit})', floats[..., columns], compiled[..., columns])


def test_the_compiled_linear_solves_agree_with_numpy(workspace: Workspace) -> None:
    """Newton's step J⁻¹·r and the gravity compensation's (Jᵀ)⁻¹·w, by the compiled
    elimination and by re-solving with its factors (the refresh's last correction)."""
    _, jacobians = compiled_legs(workspace.rotation, workspace.translation)
    rng = np.random.default_rng(SEED + 4)
    work, pivots, solved, resolved = np.empty((6, 7)), np.empty(6, dtype=np.int64), np.empty(6), np.empty(6)
    worst = 0.0
    for jacobian in (*jacobians, *np.ascontiguousarray(jacobians.transpose(0, 2, 1))):
        b = rng.uniform(-1e-3, 1e-3, 6)
        expected = np.linalg.solve(jacobian, b)
        _solve6(jacobian, b, solved, work, pivots)
        _resolve6(work, pivots, b, resolved)
        scale = np.abs(expected).max()
        worst = max(worst, np.abs(solved - expected).max() / scale, np.abs(resolved - expected).max() / scale)
    assert worst <= 1e-12, f'the compiled solves differ from numpy by up to {worst:.3g} of the solution'


def test_rotation_updates_agree(workspace: Workspace) -> None:
    """exp([w]x)·R: hand-written on floats (``forward``), compiled (the refresh) and scipy's
    (``forward_batch``), for Newton steps from 0.1 rad down to 1e-12 rad and none at all."""
    rng = np.random.default_rng(SEED + 1)
    n = len(workspace.poses)
    steps = rng.uniform(-0.1, 0.1, (n, 3)) * 10.0 ** -rng.integers(0, 12, (n, 1))
    steps[0] = 0.0
    floats = np.stack([rotate_floats(w.tolist(), r.tolist()) for w, r in zip(steps, workspace.rotation)])
    compiled = workspace.rotation.copy()
    for w, r in zip(steps, compiled):
        rotate_compiled(r, *w)
    scipy = Rotation.from_rotvec(steps).as_matrix() @ workspace.rotation
    assert_agree('rotation update, floats and compiled', floats, compiled)
    assert_agree('rotation update, floats and scipy', floats, scipy)


def test_forward_kinematics_agree(workspace: Workspace) -> None:
    """Every FK path finds the pose the joints came from: floats from the home estimate and
    from a seed, the batch from seeds a few mm away (its use: tracking a moving couch), the
    plant's compiled refresh from home and from seeds 0.1 mm away (its 4 ms move), and the
    plant's pose read (``platform_poses``)."""
    u = workspace.joints
    rotation_2mm, translation_2mm = seeds_near(workspace, 0.002, SEED + 2)
    rotation_near, translation_near = seeds_near(workspace, 1e-4, SEED + 3)
    home = np.tile(np.eye(3), (len(u), 1, 1)), np.zeros((len(u), 3))
    seeded = np.stack([HEXAPOD.forward(q, seed=pose_of(r, t))
                       for q, r, t in zip(u, rotation_near, translation_near)])
    batch_rotation, batch_translation, residual = HEXAPOD.forward_batch(u, rotation_2mm, translation_2mm)
    assert residual.max() < TOLERANCE
    results = {
        'floats from home': np.stack([HEXAPOD.forward(q) for q in u]),
        'floats from a seed': seeded,
        'batch from 2 mm': pose_of(batch_rotation, batch_translation),
        'compiled from home': pose_of(*compiled_forward(u, *home)),
        'compiled from 0.1 mm': pose_of(*compiled_forward(u, rotation_near, translation_near)),
        'compiled pose read from home': compiled_pose_read(u),
    }
    for name, poses in results.items():
        assert_agree(f'FK {name} and the pose (m)', poses[:, :3, 3], workspace.translation)
        assert_agree(f'FK {name} and the pose (rad)',
                     rotation_between(poses[:, :3, :3], workspace.rotation), 0.0)
        reference = results['floats from home']
        assert_agree(f'FK {name} and Hexapod.forward (m)', poses[:, :3, 3], reference[:, :3, 3])
        assert_agree(f'FK {name} and Hexapod.forward (rad)',
                     rotation_between(poses[:, :3, :3], reference[:, :3, :3]), 0.0)


def test_the_refresh_of_a_moving_plant_agrees_with_forward() -> None:
    """In the plant the refresh starts from the last pose moved on by the twist; along a
    combined 3° move every refreshed pose is Hexapod.forward of the joints."""
    plant = Plant(default_parameters())
    plant.set_pose_reference(pose_from_correction([0.02, -0.03, 0.01], np.radians([3.0, -2.0, 3.0])))
    worst_m = worst_rad = 0.0
    for _ in range(1000):
        plant.run(plant.params.refresh_steps)
        platform = hexapod_mechanics(plant).platform
        expected = HEXAPOD.forward(plant.joints[0])
        worst_m = max(worst_m, float(np.abs(platform.translation[0] - expected[:3, 3]).max()))
        worst_rad = max(worst_rad, float(rotation_between(platform.rotation, expected[None, :3, :3])[0]))
    assert np.abs(plant.joint_velocities).max() > 0.0
    assert worst_m <= TOLERANCE and worst_rad <= TOLERANCE, (worst_m, worst_rad)


def pose_of(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 poses from rotations (..., 3, 3) and translations (..., 3)."""
    pose = np.zeros((*rotation.shape[:-2], 4, 4))
    pose[..., :3, :3] = rotation
    pose[..., :3, 3] = translation
    pose[..., 3, 3] = 1.0
    return pose
