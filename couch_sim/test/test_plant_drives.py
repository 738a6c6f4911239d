"""The hexapod's leg drives: motor, play and transmission (``kernels.Drives``)."""

from __future__ import annotations

import numpy as np
import pytest

from couch_kinematics.poses import pose_from_correction
from couch_sim.errors import ParameterError
from couch_sim.plant.core import Plant, default_parameters
from couch_sim.plant.kernels import transmitted_force
from couch_sim.plant.mechanics import HexapodMechanics

PARAMS = default_parameters()
PLAY_M = 0.5e-3
#: Drives on the end legs 1 and 4 only, with 0.5 mm of play.
END_DRIVES = {'drive_stiffness_n_m': [2e6, 0.0, 0.0, 2e6, 0.0, 0.0],
              'drive_damping_n_s_m': 4000.0,
              'drive_play_m': [PLAY_M, 0.0, 0.0, PLAY_M, 0.0, 0.0],
              'motor_mass_kg': 10.0}
MOVE = pose_from_correction([0.003, -0.004, 0.006], np.radians([0.5, -0.3, 0.2]))


def with_mechanics(**changes: object) -> Plant:
    return Plant(PARAMS.with_values(mechanics={**PARAMS.mechanics, **changes}))


def drives_of(plant: Plant) -> HexapodMechanics:
    assert isinstance(plant.mechanics, HexapodMechanics)
    return plant.mechanics


def test_dead_band_passes_nothing_and_pushes_only_beyond_it() -> None:
    k, c, play = 2e6, 4000.0, 1e-3
    for gap in (-0.5e-3, -0.2e-3, 0.0, 0.3e-3, 0.5e-3):
        assert transmitted_force(gap, 0.1, k, c, play) == 0.0
    assert transmitted_force(0.6e-3, 0.0, k, c, play) == pytest.approx(k * 0.1e-3)
    assert transmitted_force(-0.7e-3, 0.0, k, c, play) == pytest.approx(-k * 0.2e-3)
    assert transmitted_force(0.6e-3, 0.01, k, c, play) == pytest.approx(k * 0.1e-3 + c * 0.01)
    # Separating fast: the damper would pull, the contact does not.
    assert transmitted_force(0.6e-3, -1.0, k, c, play) == 0.0
    assert transmitted_force(-0.6e-3, 1.0, k, c, play) == 0.0
    # Without play the band is the point gap = 0.
    assert transmitted_force(1e-6, 0.0, k, 0.0, 0.0) == pytest.approx(2.0)


def test_rigid_drives_by_default_and_when_given_as_zero() -> None:
    runs = []
    for plant in (Plant(PARAMS), with_mechanics(drive_stiffness_n_m=0.0, drive_play_m=0.0,
                                                drive_damping_n_s_m=0.0, motor_mass_kg=0.0)):
        assert not (drives_of(plant).drives.stiffness > 0.0).any()
        plant.set_pose_reference(MOVE)
        plant.run(1500)
        runs.append((plant.joints.copy(), plant.force.copy()))
    for a, b in zip(*runs):
        assert np.array_equal(a, b)


def test_stiff_drives_without_play_follow_the_rigid_plant() -> None:
    rigid = Plant(PARAMS)
    stiff = with_mechanics(**{**END_DRIVES, 'drive_play_m': 0.0, 'drive_stiffness_n_m': 2e6})
    for plant in (rigid, stiff):
        plant.set_pose_reference(MOVE)
        plant.run(3000)
    assert np.abs(stiff.joints - rigid.joints).max() < 2e-6


def test_reset_seats_the_motors_against_the_gravity_load() -> None:
    plant = with_mechanics(**END_DRIVES)
    mech = drives_of(plant)
    load = mech.platform.feedforward[0]
    gap = mech.drives.position[0] - plant.joints[0]
    for j in (0, 3):
        assert np.sign(gap[j]) == np.sign(load[j])
        assert abs(gap[j]) == pytest.approx(0.5 * PLAY_M + abs(load[j]) / 2e6)
    start = plant.joints.copy()
    plant.run(2000)
    assert np.abs(plant.joints - start).max() < 1e-8  # at rest: nothing drops through the play


def test_slider_waits_until_the_motor_has_crossed_the_play() -> None:
    # Without gravity nothing preloads the drives: the motors sit in the middle of the play
    # and the end legs' sliders move only once their motor has taken up half of it.
    plant = with_mechanics(**END_DRIVES, gravity_m_s2=0.0)
    mech = drives_of(plant)
    assert np.array_equal(mech.drives.position, plant.joints)
    plant.set_pose_reference(pose_from_correction([0.002, 0.0, 0.0], [0.0, 0.0, 0.0]))
    motor_at_first_motion = None
    for _ in range(3000):
        plant.step()
        if motor_at_first_motion is None and abs(plant.joints[0, 0]) > 1e-7:
            motor_at_first_motion = mech.drives.position[0, 0]
    assert motor_at_first_motion is not None
    assert abs(motor_at_first_motion) >= 0.5 * PLAY_M
    # It still arrives: the controller reads the slider.
    assert plant.joints[0, 0] == pytest.approx(0.002, abs=2e-5)
    assert mech.drives.position[0, 0] - plant.joints[0, 0] <= 0.5 * PLAY_M + 1e-4


def test_estop_holds_the_motors() -> None:
    plant = with_mechanics(**END_DRIVES)
    plant.set_pose_reference(MOVE)
    plant.run(1000)
    plant.estop()
    mech = drives_of(plant)
    assert not mech.drives.velocity.any()
    before = mech.drives.position.copy()
    plant.run(100)
    assert np.array_equal(mech.drives.position, before)


@pytest.mark.parametrize(('changes', 'match'), [
    ({'drive_play_m': -1e-3}, r'drive_play_m = \[-0.001, .*expected finite >= 0'),
    ({'drive_stiffness_n_m': float('nan')}, r'drive_stiffness_n_m = \[nan'),
    ({'drive_stiffness_n_m': [1e6, 0, 0, 0, 0, 0], 'motor_mass_kg': 0.0},
     r'legs \[1\] have a drive of finite stiffness'),
])
def test_bad_drive_parameters_are_refused(changes: dict[str, object], match: str) -> None:
    with pytest.raises(ParameterError, match=match):
        with_mechanics(**changes)
