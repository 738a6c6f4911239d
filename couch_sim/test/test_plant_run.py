"""``Plant.run(k)``, one compiled call, is ``k`` calls of ``Plant.step()`` to the bit.

Two plants of one model get the same seeded random references; one advances by ``run(k)``,
the other by ``k`` steps, in chunks that cross the hexapod's refreshes, through stop, halt,
e-stop and reset_mode, with and without a command delay, and into a fault. After every chunk
every state array is exactly equal (``np.array_equal``), and so are the poses.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from couch_kinematics.poses import pose_from_correction
from couch_sim.errors import PlantFault
from couch_sim.plant.core import PARALLEL_FROM, Plant, PlantMode
from couch_sim.plant.mechanics import HexapodMechanics
from couch_sim.plant.parameters import default_parameters

#: Chunk lengths: below, at and across the hexapod's refresh interval (4 steps) and the
#: command delays (5 and 20 steps).
CHUNKS = (1, 3, 4, 5, 7, 10, 13, 2, 21, 10)


def by_run(plant: Plant, steps: int) -> None:
    plant.run(steps)


def by_step(plant: Plant, steps: int) -> None:
    for _ in range(steps):
        plant.step()


Advance = Callable[[Plant, int], None]


def state(plant: Plant) -> dict[str, np.ndarray]:
    """Every array the steps write, the step count and the poses (copies)."""
    arrays = {
        'joints': plant.joints, 'joint velocities': plant.joint_velocities,
        'joint accelerations': plant.joint_accelerations, 'forces': plant.force,
        'trajectory position': plant.trajectory_position,
        'trajectory velocity': plant.trajectory_velocity,
        'last reference': plant.control.last_reference, 'PID state': plant.control.pid,
        'extension angle': plant.extension_angle_rad,
        'extension rate': plant.extension_rate_rad_s,
        'steps': np.array(plant.steps), 'mode': np.array(plant.mode.value),
    }
    if isinstance(plant.mechanics, HexapodMechanics):
        arrays.update({f'platform {k}': v for k, v in plant.mechanics.platform._asdict().items()})
    try:
        arrays['platform poses'] = plant.platform_poses()
        arrays['table-top poses'] = plant.table_top_poses()
    except PlantFault as err:
        arrays['pose fault'] = np.array(str(err))
    return {name: np.array(value, copy=True) for name, value in arrays.items()}


def assert_same(ran: Plant, stepped: Plant, when: str) -> None:
    a, b = state(ran), state(stepped)
    assert a.keys() == b.keys(), when
    differ = [name for name in a if not np.array_equal(a[name], b[name], equal_nan=a[name].dtype.kind == 'f')]
    assert not differ, f'{when}: run and step differ in {differ}'


def random_reference(rng: np.random.Generator, n: int) -> np.ndarray:
    """n table-top poses within ±4 mm and ±0.4° of home (every model reaches them)."""
    return np.stack([pose_from_correction(rng.uniform(-0.004, 0.004, 3),
                                          np.radians(rng.uniform(-0.4, 0.4, 3)))
                     for _ in range(n)])


def twins(model: str, n: int, delay_s: float | None) -> tuple[Plant, Plant]:
    params = default_parameters(model)
    if delay_s is not None:
        params = params.with_values(command_delay_s=delay_s)
    return Plant(params, n), Plant(params, n)


def in_chunks(ran: Plant, stepped: Plant, rng: np.random.Generator, label: str) -> None:
    """The chunks, most of them after a new random reference; compared after each."""
    for k in CHUNKS:
        if ran.mode is PlantMode.RUNNING and rng.random() < 0.7:
            poses = random_reference(rng, ran.n)
            for plant in (ran, stepped):
                plant.set_pose_reference(poses)
        by_run(ran, k)
        by_step(stepped, k)
        assert_same(ran, stepped, f'{label}, after {ran.steps} steps')


@pytest.mark.parametrize('delay_s', [None, 0.0], ids=['packaged delay', 'no delay'])
@pytest.mark.parametrize('n', [1, 4])
@pytest.mark.parametrize('model', ['tilt_roll', 'hexapod', 'pps'])
def test_run_equals_steps(model: str, n: int, delay_s: float | None) -> None:
    ran, stepped = twins(model, n, delay_s)
    assert delay_s == 0.0 or ran.params.delay_steps > 0
    rng = np.random.default_rng(20)
    in_chunks(ran, stepped, rng, 'moving')
    for plant in (ran, stepped):
        plant.stop()
    in_chunks(ran, stepped, rng, 'stopped')
    for plant in (ran, stepped):
        plant.reset_mode()
    in_chunks(ran, stepped, rng, 'after the stop')
    for plant in (ran, stepped):
        plant.halt()
    in_chunks(ran, stepped, rng, 'halted')
    for plant in (ran, stepped):
        plant.estop()
    in_chunks(ran, stepped, rng, 'e-stopped')
    for plant in (ran, stepped):
        plant.reset_mode()
    in_chunks(ran, stepped, rng, 'after the e-stop')
    for plant in (ran, stepped):
        plant.reset()
    in_chunks(ran, stepped, rng, 'after a reset')
    assert np.abs(ran.joint_velocities).max() > 0.0  # it moved


def test_run_equals_steps_on_all_cores() -> None:
    """From PARALLEL_FROM couches on, each step's loop over the couches runs in parallel."""
    ran, stepped = twins('hexapod', PARALLEL_FROM, None)
    in_chunks(ran, stepped, np.random.default_rng(21), 'in parallel')


def fault_of(advance: Advance, plant: Plant, steps: int) -> tuple[type[Exception], str] | None:
    """The advance's exception (its type and message), or None."""
    try:
        advance(plant, steps)
    except PlantFault as err:
        return type(err), str(err)
    return None


@pytest.mark.parametrize('n', [1, 4])
def test_a_fault_stops_the_run_where_the_steps_stop(n: int) -> None:
    """A refresh that fails mid-run raises what the step would raise, and leaves the plant
    as the faulting step left it (that step not counted); a second run faults again."""
    ran, stepped = twins('hexapod', n, None)
    rng = np.random.default_rng(22)
    in_chunks(ran, stepped, rng, 'moving')
    before = ran.steps
    for plant in (ran, stepped):
        plant.joints[-1, 0] = 0.9  # out of reach: the next refresh does not converge
    faults = [fault_of(by_run, ran, 25), fault_of(by_step, stepped, 25)]
    assert faults[0] == faults[1]
    assert faults[0] == (PlantFault, 'forward kinematics of the measured joints diverged '
                                     '(residual inf m)')
    assert before < ran.steps < before + 25  # mid-run
    assert_same(ran, stepped, 'at the fault')
    assert fault_of(by_run, ran, 3) == fault_of(by_step, stepped, 3) is not None
    assert_same(ran, stepped, 'after the second fault')


def test_a_run_of_no_steps_changes_nothing() -> None:
    plant, untouched = twins('hexapod', 1, None)
    poses = random_reference(np.random.default_rng(23), 1)
    for p in (plant, untouched):
        p.set_pose_reference(poses)
    plant.run(0)
    plant.run(-3)
    assert_same(plant, untouched, 'after runs of 0 and -3 steps')
