"""The plant core: determinism, step response, extension, stop/e-stop, refusals, batches."""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from couch_kinematics.hexapod import Hexapod
from couch_kinematics.models import load_model
from couch_kinematics.poses import pose_from_correction, pose_residual
from couch_sim.errors import CommandError, ParameterError, PlantFault
from couch_sim.plant.core import Plant, PlantMode, PlantParameters, default_parameters
from couch_sim.plant.mechanics import MECHANICS, HexapodMechanics, SerialMechanics

PARAMS = default_parameters()
UP_10_MM = pose_from_correction([0.0, 0.0, 0.01], [0.0, 0.0, 0.0])


def hexapod_mechanics(plant: Plant) -> HexapodMechanics:
    assert isinstance(plant.mechanics, HexapodMechanics)
    return plant.mechanics


def _step_log(plant: Plant, steps: int) -> tuple[np.ndarray, np.ndarray]:
    z, phi = [], []
    for _ in range(steps):
        plant.step()
        z.append(plant.platform_poses()[0, 2, 3])
        phi.append(plant.extension_angle_rad[0])
    return np.array(z), np.array(phi)


def test_same_inputs_give_bit_identical_outputs() -> None:
    runs = []
    for _ in range(2):
        plant = Plant(PARAMS)
        plant.set_pose_reference(pose_from_correction([0.003, -0.004, 0.006], np.radians([0.5, -0.3, 0.2])))
        plant.run(1500)
        runs.append((plant.joints.copy(), plant.extension_angle_rad.copy(), plant.force.copy()))
    for a, b in zip(*runs):
        assert np.array_equal(a, b)


def test_time_advances_exactly_one_step_at_a_time() -> None:
    plant = Plant(PARAMS)
    plant.run(1234)
    assert plant.steps == 1234
    assert plant.time_s == 1234 * PARAMS.step_s


def test_vertical_step_settles_without_overshoot() -> None:
    plant = Plant(PARAMS)
    plant.set_pose_reference(UP_10_MM)
    z, _ = _step_log(plant, 5000)
    assert z.max() <= 0.01 + 5e-5  # less than 0.05 mm above the target
    assert z.min() >= -5e-5  # no dip against the motion
    assert abs(z[-1] - 0.01) < 5e-5
    settled = np.flatnonzero(np.abs(z - 0.01) > 1e-4)[-1] * PARAMS.step_s
    assert settled < 2.5


@pytest.mark.parametrize('degrees', [2.0, 3.0])
def test_rotations_about_all_three_axes_settle(degrees: float) -> None:
    # Gravity compensation at the measured pose: compensated at the trajectory generator's
    # pose instead, the legs' geometric stiffness cancelled kp here and the couch crept (2°)
    # or ran away (3°).
    target = pose_from_correction([0.005, 0.005, -0.005], np.radians([degrees, degrees, -degrees]))
    plant = Plant(PARAMS)
    plant.set_pose_reference(target)
    plant.run(6000)
    pose = plant.platform_poses()[0]
    assert np.linalg.norm(pose[:3, 3] - target[:3, 3]) < 5e-5  # within 0.05 mm
    angle = np.arccos(np.clip((np.trace(pose[:3, :3].T @ target[:3, :3]) - 1) / 2, -1, 1))
    assert math.degrees(angle) < 0.01  # the controller's settling tolerance
    assert np.abs(plant.joint_velocities).max() < 1e-4  # at rest


def test_a_vertical_step_tilts_the_extension() -> None:
    plant = Plant(PARAMS)
    plant.set_pose_reference(pose_from_correction([0.0, 0.0, 0.02], [0.0, 0.0, 0.0]))
    _, phi = _step_log(plant, 6000)
    assert np.abs(phi).max() > 2e-4  # the extension swings while the platform accelerates
    assert abs(phi[-1]) < 0.3 * np.abs(phi).max()  # and comes back as it stops
    poses = plant.table_top_poses()
    assert poses.shape == (1, 4, 4)


def test_command_delay_holds_the_reference_back() -> None:
    plant = Plant(PARAMS)
    plant.set_pose_reference(UP_10_MM)
    plant.run(PARAMS.delay_steps)
    assert np.array_equal(plant.trajectory_position, np.zeros((1, 6)))
    plant.run(2)
    assert np.abs(plant.trajectory_position).max() > 0.0


def test_batch_plants_equal_single_plants() -> None:
    poses = np.stack([pose_from_correction([0.0, 0.0, 0.004 * k], [0.0, 0.0, 0.0]) for k in range(3)])
    batch = Plant(PARAMS, n=3)
    batch.set_pose_reference(poses)
    batch.run(800)
    for k in range(3):
        single = Plant(PARAMS)
        single.set_pose_reference(poses[k])
        single.run(800)
        np.testing.assert_allclose(batch.joints[k], single.joints[0], rtol=0, atol=1e-15)


def test_refused_pose_leaves_the_reference_alone() -> None:
    plant = Plant(PARAMS)
    plant.set_pose_reference(UP_10_MM)
    before = plant.reference.copy()
    with pytest.raises(CommandError, match='base_leg_.* outside its limit'):
        plant.set_pose_reference(pose_from_correction([0.0, 0.4, 0.0], [0.0, 0.0, 0.0]))
    nan_pose = np.eye(4)
    nan_pose[0, 3] = math.nan
    with pytest.raises(CommandError, match='non-finite'):
        plant.set_pose_reference(nan_pose)
    with pytest.raises(CommandError, match=r'expected shape \(6,\)'):
        plant.set_joint_reference([0.0] * 5)
    with pytest.raises(CommandError, match='base_leg_2 is nan'):
        plant.set_joint_reference([0.0, math.nan, 0.0, 0.0, 0.0, 0.0])
    assert np.array_equal(plant.reference, before)


def test_stop_decelerates_and_holds() -> None:
    plant = Plant(PARAMS)
    plant.set_pose_reference(pose_from_correction([0.0, 0.02, 0.0], [0.0, 0.0, 0.0]))
    plant.run(600)
    moving = plant.trajectory_velocity.copy()
    assert np.abs(moving).max() > 0.005
    plant.stop()
    assert plant.mode is PlantMode.STOPPED
    with pytest.raises(CommandError, match='stopped'):
        plant.set_pose_reference(UP_10_MM)
    before = plant.trajectory_velocity.copy()
    plant.step()
    assert np.abs(plant.trajectory_velocity - before).max() <= PARAMS.accel_limit[0] * PARAMS.step_s * (1 + 1e-9)
    plant.run(3000)
    assert np.abs(plant.joint_velocities).max() < 1e-5
    plant.reset_mode()
    plant.set_pose_reference(UP_10_MM)  # accepted again


def test_estop_brakes_at_once_and_refuses_until_reset() -> None:
    plant = Plant(PARAMS)
    plant.set_pose_reference(pose_from_correction([0.0, 0.02, 0.0], [0.0, 0.0, 0.0]))
    plant.run(800)
    plant.estop()
    frozen = plant.joints.copy()
    assert (plant.joint_velocities == 0.0).all()
    plant.run(500)
    assert np.array_equal(plant.joints, frozen)
    with pytest.raises(CommandError, match='estopped'):
        plant.set_joint_reference(np.zeros(6))
    plant.reset_mode()
    assert plant.mode is PlantMode.RUNNING
    plant.run(500)
    np.testing.assert_allclose(plant.joints, frozen, atol=2e-5)  # holds where it stopped


# ---------------------------------------------------------------- stops within the limits

MODELS = ('tilt_roll', 'hexapod', 'pps')
#: The peak |measured joint acceleration| of a stop, relative to the joint's acceleration
#: limit: the drives follow the trajectory generator with some lag (bench/bench_stops.py).
MEASURED_MARGIN = 1.1


def _at_full_speed(model: str, synchronize: bool = True) -> Plant:
    """A couch of ``model`` on a move of every joint, 0.3 s after its leading joint reached
    the speed limit (joints running forward and backward)."""
    params = default_parameters(model).with_values(synchronize=synchronize)
    plant = Plant(params)
    if model == 'hexapod':
        goal = plant.kinematics.inverse(pose_from_correction([0.02, 0.08, 0.03], np.radians([1.0, -0.5, 1.5])))
    else:
        goal = np.array([1.0, -0.7, 0.5, -0.85, 0.4, -0.6]) * params.speed_limit * 3.0
    plant.set_joint_reference(goal)
    ramp_s = float(np.max(params.speed_limit / params.accel_limit))
    plant.run(round((params.command_delay_s + ramp_s + 0.3) / params.step_s))
    assert np.max(np.abs(plant.trajectory_velocity) / params.speed_limit) == pytest.approx(1.0)
    return plant


def _record(plant: Plant, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The measured and the trajectory generator's joint velocities, now and after each of
    ``steps`` steps: (steps + 1, 6) each."""
    measured, trajectory = [plant.joint_velocities[0].copy()], [plant.trajectory_velocity[0].copy()]
    for _ in range(steps):
        plant.step()
        measured.append(plant.joint_velocities[0].copy())
        trajectory.append(plant.trajectory_velocity[0].copy())
    return np.array(measured), np.array(trajectory)


def _peaks(plant: Plant, *records: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Peak |measured| and |trajectory| joint acceleration over consecutive records, per
    joint, relative to the joints' acceleration limits."""
    limit = plant.params.accel_limit * plant.params.step_s
    measured = np.concatenate([r[0][1:] if k else r[0] for k, r in enumerate(records)])
    trajectory = np.concatenate([r[1][1:] if k else r[1] for k, r in enumerate(records)])
    return (np.abs(np.diff(measured, axis=0)).max(axis=0) / limit,
            np.abs(np.diff(trajectory, axis=0)).max(axis=0) / limit)


def _at_rest(plant: Plant) -> bool:
    return bool((np.abs(plant.joint_velocities) < 0.01 * plant.params.speed_limit).all()
                and (plant.trajectory_velocity == 0.0).all())


@pytest.mark.parametrize('synchronize', [True, False], ids=['synchronized', 'unsynchronized'])
@pytest.mark.parametrize('model', MODELS)
def test_a_stop_at_full_speed_brakes_within_the_joints_limits(model: str, synchronize: bool) -> None:
    plant = _at_full_speed(model, synchronize)
    start, velocity = plant.trajectory_position.copy(), plant.trajectory_velocity.copy()
    plant.stop()
    measured_peak, trajectory_peak = _peaks(plant, _record(plant, 3000))
    assert trajectory_peak.max() <= 1.0 + 1e-9
    assert measured_peak.max() <= MEASURED_MARGIN, measured_peak
    assert _at_rest(plant)
    np.testing.assert_allclose(plant.trajectory_position, plant.reference, rtol=0, atol=1e-12)
    if synchronize:  # on its path: every joint covered the same share of its velocity
        share = (plant.trajectory_position - start) / velocity
        np.testing.assert_allclose(share, share[0, 0], rtol=1e-6)


@pytest.mark.parametrize('delay_ms', [1, 10, 100])
@pytest.mark.parametrize('model', MODELS)
def test_a_reset_during_braking_keeps_the_ramp(model: str, delay_ms: int) -> None:
    """Issue 30's probe: a stop and a reset back to back stopped the hexapod at 626 mm/s²
    (its limit 72.93): the reset froze the trajectory at the measured joints, at rest."""
    plant, stopped = _at_full_speed(model), _at_full_speed(model)
    plant.stop()
    stopped.stop()
    braking = _record(plant, delay_ms)
    plant.reset_mode()
    assert plant.mode is PlantMode.RUNNING
    measured_peak, trajectory_peak = _peaks(plant, braking, _record(plant, 3000 - delay_ms))
    assert trajectory_peak.max() <= 1.0 + 1e-9
    assert measured_peak.max() <= MEASURED_MARGIN, measured_peak
    assert _at_rest(plant)
    stopped.run(3000)
    # It braked as the stop alone did, to the same place, and holds there.
    np.testing.assert_array_equal(plant.trajectory_position, stopped.trajectory_position)
    np.testing.assert_allclose(plant.joints, stopped.joints, rtol=0, atol=1e-12)


@pytest.mark.parametrize('model', MODELS)
def test_after_a_reset_during_braking_a_new_reference_is_followed_within_the_limits(model: str) -> None:
    plant = _at_full_speed(model)
    plant.stop()
    braking = _record(plant, 10)
    plant.reset_mode()
    plant.set_joint_reference(np.zeros(6))  # back where the move began
    _, trajectory_peak = _peaks(plant, braking, _record(plant, 6000))
    assert trajectory_peak.max() <= 1.0 + 1e-9
    np.testing.assert_allclose(plant.joints, 0.0, rtol=0, atol=1e-5)


@pytest.mark.parametrize('model', MODELS)
def test_a_halt_brakes_within_the_limits_and_still_takes_references(model: str) -> None:
    plant, stopped = _at_full_speed(model), _at_full_speed(model)
    plant.halt()
    stopped.stop()
    assert plant.mode is PlantMode.RUNNING
    measured_peak, trajectory_peak = _peaks(plant, _record(plant, 3000))
    assert trajectory_peak.max() <= 1.0 + 1e-9
    assert measured_peak.max() <= MEASURED_MARGIN, measured_peak
    assert _at_rest(plant)
    stopped.run(3000)
    np.testing.assert_array_equal(plant.trajectory_position, stopped.trajectory_position)
    plant.set_joint_reference(np.zeros(6))  # accepted: the couch is running
    plant.run(6000)
    np.testing.assert_allclose(plant.joints, 0.0, rtol=0, atol=1e-5)


def test_a_halt_mid_braking_and_a_new_reference_follow_from_the_motion() -> None:
    """A reference after a halt, while the couch still brakes, starts from that motion: no
    jump of the trajectory's velocity."""
    plant = _at_full_speed('hexapod')
    plant.halt()
    braking = _record(plant, 100)
    plant.set_joint_reference(np.zeros(6))
    measured_peak, trajectory_peak = _peaks(plant, braking, _record(plant, 4000))
    assert trajectory_peak.max() <= 1.0 + 1e-9
    assert measured_peak.max() <= MEASURED_MARGIN, measured_peak


def test_a_halt_does_not_release_an_estop() -> None:
    plant = _at_full_speed('pps')
    plant.estop()
    frozen = plant.joints.copy()
    plant.halt()
    assert plant.mode is PlantMode.ESTOPPED
    plant.run(100)
    assert np.array_equal(plant.joints, frozen)


@pytest.mark.parametrize('model', ['pps', 'tilt_roll'])
def test_serial_plants_follow_joint_setpoints(model: str) -> None:
    plant = Plant(default_parameters(model))
    target = np.array([0.01, -0.01, 0.005, 0.02, 0.01, -0.01]) if model == 'pps' else \
        np.array([0.01, -0.01, 0.005, 0.02, 0.002, -0.002])
    plant.set_joint_reference(target)
    plant.run(6000)
    np.testing.assert_allclose(plant.joints[0], target, atol=1e-5)
    assert plant.platform_poses().shape == (1, 4, 4)


def test_a_pose_read_between_refreshes_is_the_pose_of_the_joints_now() -> None:
    plant = Plant(PARAMS)
    plant.set_pose_reference(pose_from_correction([0.0, 0.02, 0.01], np.radians([1.0, 0.0, -1.0])))
    plant.run(600)  # moving, just refreshed
    hexapod = Hexapod()
    for _ in range(PARAMS.refresh_steps - 1):
        plant.step()
        expected = hexapod.forward(plant.joints[0])
        translation_m, rotation_rad = pose_residual(plant.platform_poses()[0], expected)
        assert translation_m < 1e-9 and rotation_rad < 1e-9
        on_extension = hexapod_mechanics(plant).on_extension(expected, float(plant.extension_angle_rad[0]))
        np.testing.assert_allclose(plant.table_top_poses()[0], on_extension, rtol=0, atol=1e-9)
    # The last refresh's pose, 3 ms old, is not the couch's.
    assert np.abs(hexapod_mechanics(plant).platform.translation[0] - expected[:3, 3]).max() > 1e-5


@pytest.mark.parametrize('joints', [[0.9, 0.0, 0.0, 0.0, 0.0, 0.0], [math.nan, 0.0, 0.0, 0.0, 0.0, 0.0]],
                         ids=['out of reach', 'nan'])
def test_joints_without_a_pose_are_a_plant_fault(joints: list[float]) -> None:
    plant = Plant(PARAMS)
    plant.joints[0] = joints
    with pytest.raises(PlantFault, match=r'forward kinematics of the measured joints did not converge '
                                         r'\(residual (inf|nan) m, tolerance 1e-12 m\)'):
        plant.platform_poses()
    with pytest.raises(PlantFault, match='forward kinematics of the measured joints diverged'):
        plant.run(PARAMS.refresh_steps)  # the refresh: a fault, not a ZeroDivisionError
    serial = Plant(default_parameters('tilt_roll'))
    serial.joints[0] = [0.0, 0.0, 0.0, 0.0, 1.0, -1.0]  # actuators a metre apart
    with pytest.raises(PlantFault, match='forward kinematics of the measured joints failed: '
                                         'tilt/roll .* did not converge'):
        serial.table_top_poses()


def test_each_model_has_its_mechanics_and_refuses_a_malformed_section(monkeypatch: pytest.MonkeyPatch) -> None:
    for model, kind in (('hexapod', HexapodMechanics), ('pps', SerialMechanics), ('tilt_roll', SerialMechanics)):
        assert type(Plant(default_parameters(model)).mechanics) is kind
    mechanics = {k: v for k, v in PARAMS.mechanics.items() if k != 'slider_mass_kg'}
    with pytest.raises(ParameterError, match=r"hexapod.yaml: missing or malformed mechanics 'slider_mass_kg'"):
        Plant(PARAMS.with_values(mechanics=mechanics))
    monkeypatch.delitem(MECHANICS, 'pps')
    with pytest.raises(ParameterError, match=r"no mechanics for model 'pps' \(known: hexapod, tilt_roll\)"):
        Plant(default_parameters('pps'))


def test_parameter_errors(tmp_path: Path) -> None:
    with pytest.raises(ParameterError, match='cannot read plant parameters'):
        PlantParameters.load(tmp_path / 'none.yaml')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('model: hexapod\nstep_s: 0.001\n')
    with pytest.raises(ParameterError, match='missing or malformed'):
        PlantParameters.load(bad)
    with pytest.raises(ParameterError, match=r'kp = \[-1.0'):
        PARAMS.with_values(kp=np.full(6, -1.0))
    with pytest.raises(ParameterError, match='step_s = 0.5'):
        PARAMS.with_values(step_s=0.5)


def test_the_speed_and_acceleration_limits_are_the_models_not_the_plant_files(tmp_path: Path) -> None:
    """The plant's trajectory generator limits the joints with the kinematics model's
    joint_limits (the ones the controller plans with); a plant file of the old layout, with
    limits of its own, is refused rather than silently disagreeing with the planner."""
    model = load_model('hexapod')
    np.testing.assert_array_equal(PARAMS.speed_limit, model.velocity_limits)
    np.testing.assert_array_equal(PARAMS.accel_limit, model.acceleration_limits)
    old = tmp_path / 'old.yaml'
    packaged = (resources.files('couch_sim.plant') / 'params' / 'hexapod.yaml').read_text()
    old.write_text(packaged.replace('trajectory:\n', 'trajectory:\n  speed_limit_m_s: 0.05\n'))
    with pytest.raises(ParameterError, match=r'trajectory\.speed_limit_m_s is no longer read: .*joint_limits'):
        PlantParameters.load(old)


def test_parallel_batch_equals_single_plants() -> None:
    from couch_sim.plant.core import PARALLEL_FROM

    n = PARALLEL_FROM + 2
    poses = np.stack([pose_from_correction([0.0, 0.0005 * k, 0.0], [0.0, 0.0, 0.0]) for k in range(n)])
    batch = Plant(PARAMS, n=n)
    batch.set_pose_reference(poses)
    batch.run(300)
    single = Plant(PARAMS)
    single.set_pose_reference(poses[-1])
    single.run(300)
    np.testing.assert_allclose(batch.joints[-1], single.joints[0], rtol=0, atol=1e-15)
    # Every state the step writes, the extension's too (numba's parallel loop has lost writes
    # to arrays unpacked from a record).
    assert abs(single.extension_angle_rad[0]) > 0.0
    np.testing.assert_array_equal(batch.extension_angle_rad[-1], single.extension_angle_rad[0])
    np.testing.assert_array_equal(hexapod_mechanics(batch).platform.twist[-1],
                                  hexapod_mechanics(single).platform.twist[0])
