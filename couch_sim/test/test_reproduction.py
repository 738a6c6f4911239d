"""The default hexapod parameters reproduce Jöhl et al.'s published figures (short runs).

The full 200 s chirps are in the README's table (``couch_chirp``) and in bench/bench_plant.py.
The bands: base-leg maximum speed within Table 1's mean ± max(1.3 mm/s, 2 sd),
acceleration within mean ± (2 sd + 2 mm/s²), phase at 0.10 Hz within ±2°, magnitude within
±1 dB up to 0.3 Hz for a single direction.
"""

from __future__ import annotations

import numpy as np
import pytest

from couch_sim.plant.chirp import Chirp, analyse, run_chirp
from couch_sim.plant.core import default_parameters
from couch_sim.plant.fit import (
    PAPER_ACCEL_MM_S2,
    PAPER_PHASE_DEG,
    PAPER_SPEED_MM_S,
    direction_metrics,
    step_overshoot_m,
)

PARAMS = default_parameters()


@pytest.fixture(scope='module', params=['longitudinal', 'vertical', 'both'])
def metrics(request: pytest.FixtureRequest) -> tuple[str, dict[str, float]]:
    return request.param, direction_metrics(PARAMS, request.param)


def test_phase_at_a_tenth_of_a_hertz(metrics: tuple[str, dict[str, float]]) -> None:
    direction, m = metrics
    assert m['phase_deg'] == pytest.approx(PAPER_PHASE_DEG[direction], abs=2.0)


#: Below Table 1's band since the trajectory generator keeps its acceleration limit when a
#: synchronized speed limit falls (issue 30): the packaged fit was made with a generator that
#: then jumped to the new limit within a step (in the vertical chirp's fast end 368 steps
#: beyond the acceleration limit, up to 83 times), and those jumps lifted the vertical maximum
#: into the band (60.4 mm/s²; now 54.6, the band from 58.6). Until a new fit: expected to fail,
#: and the test says so when it passes again.
ACCEL_BELOW_THE_BAND = {'vertical'}


def test_base_leg_maxima_of_table_1(metrics: tuple[str, dict[str, float]]) -> None:
    direction, m = metrics
    speed, speed_sd = PAPER_SPEED_MM_S[direction]
    accel, accel_sd = PAPER_ACCEL_MM_S2[direction]
    assert m['max_speed_mm_s'] == pytest.approx(speed, abs=max(1.3, 2 * speed_sd))
    in_band = m['max_accel_mm_s2'] == pytest.approx(accel, abs=2 * accel_sd + 2.0)
    if direction in ACCEL_BELOW_THE_BAND:
        assert not in_band, f'{direction} acceleration back in the band: drop the exception'
        pytest.xfail(f'{direction} base-leg acceleration {m["max_accel_mm_s2"]:.1f} mm/s² below '
                     f'the band {accel - 2 * accel_sd - 2.0:.1f}-{accel + 2 * accel_sd + 2.0:.1f} '
                     'until a new fit (ACCEL_BELOW_THE_BAND)')
    assert in_band


@pytest.mark.parametrize('direction', ['longitudinal', 'vertical'])
def test_single_direction_magnitude(direction: str) -> None:
    report = analyse(run_chirp(PARAMS, direction, Chirp(f0_hz=0.05, f1_hz=0.6, duration_s=60.0)),
                     np.array([0.1, 0.2, 0.3, 0.5]))
    mag = report['bode']['mag_db']
    assert all(abs(m) <= 1.0 for m in mag[:3])  # within ±1 dB up to 0.3 Hz
    assert mag[3] < -1.0  # falling beyond 0.4 Hz


def test_both_directions_lose_magnitude_earlier() -> None:
    report = analyse(run_chirp(PARAMS, 'both', Chirp(f0_hz=0.05, f1_hz=0.6, duration_s=60.0)),
                     np.array([0.15, 0.35]))
    low, high = report['bode']['mag_db']
    assert abs(low) <= 1.0
    assert high < -1.0


def test_step_without_overshoot() -> None:
    assert step_overshoot_m(PARAMS) < 5e-5


def test_hexapod_correction_settles_when_the_controller_predicts() -> None:
    # The README's correction on the simulated couch, settled as the executor judges it
    # (table-top residual within 0.1 mm and 0.01° for 0.1 s), against the controller's
    # predicted move time, which includes the couch's lag (couch_controller.correction).
    from couch_controller.correction import MOVE_RESPONSE_TIME_CONSTANT_S, CorrectionPlanner
    from couch_kinematics.poses import pose_from_correction, pose_residual
    from couch_sim.plant.core import Plant

    plant = Plant(PARAMS)
    kin = plant.kinematics
    target = pose_from_correction([0.004, -0.012, 0.006], np.radians([1.5, 0.4, -0.6]))
    plan = CorrectionPlanner(kin, kin.velocity_limits, kin.acceleration_limits,
                             response_time_constant_s=MOVE_RESPONSE_TIME_CONSTANT_S['hexapod']
                             ).plan(target, np.eye(4), np.zeros(6), 0.0)
    plant.set_joint_reference(plan.move.goal)
    since = None
    for k in range(1, 800):
        plant.run(10)
        t_s = k * 0.01
        translation, rotation = pose_residual(target, kin.forward(plant.joints[0]))
        if translation <= 1e-4 and rotation <= np.radians(0.01):
            since = t_s if since is None else since
            if t_s - since >= 0.1:
                break
        else:
            since = None
    assert since is not None
    assert since == pytest.approx(plan.predicted_s, rel=0.1)
