"""The trajectory generator: exact within limits, limited and time-optimal otherwise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from couch_sim.plant.kernels import trajectory_synchronized
from couch_sim.plant.trajectory import TrajectoryGenerator, braking_target

T = 0.001
V, U = 0.02009, 0.07293


def _run(reference: np.ndarray, v: float = V, u: float = U) -> np.ndarray:
    tg = TrajectoryGenerator(v, u, T, (1,))
    return np.array([tg.step([r])[0] for r in reference])


def test_feasible_input_passes_unchanged() -> None:
    t = np.arange(1, 20001) * T
    # 0.1 Hz, 10 mm: 6.3 mm/s and 3.9 mm/s², inside the limits.
    reference = 0.01 * (1.0 - np.cos(2 * math.pi * 0.1 * t))  # starts at rest
    np.testing.assert_allclose(_run(reference), reference, atol=1e-15)


@pytest.mark.parametrize('height_m', [1e-7, 3e-5, 1e-3, 0.004, 0.02, 0.3])
def test_step_respects_limits_without_overshoot(height_m: float) -> None:
    out = _run(np.full(30000, height_m))
    velocity = np.diff(out, prepend=0.0) / T
    acceleration = np.diff(velocity, prepend=0.0) / T
    assert np.abs(velocity).max() <= V * (1 + 1e-12)
    assert np.abs(acceleration).max() <= U * (1 + 1e-9)
    assert out.max() <= height_m + 1e-15
    assert out[-1] == pytest.approx(height_m, abs=1e-15)


@pytest.mark.parametrize('height_m', [0.002, 0.01, 0.05])
def test_step_takes_the_minimum_time(height_m: float) -> None:
    out = _run(np.full(20000, height_m))
    arrival_s = (np.flatnonzero(np.abs(out - height_m) > 1e-12)[-1] + 1) * T
    if height_m > V * V / U:
        minimum_s = height_m / V + V / U  # accelerate, cruise, brake
    else:
        minimum_s = 2.0 * math.sqrt(height_m / U)  # accelerate, brake
    assert minimum_s - 2 * T <= arrival_s <= minimum_s + 3 * T


def test_fast_input_is_limited() -> None:
    t = np.arange(1, 10001) * T
    reference = 0.01 * np.sin(2 * math.pi * 1.0 * t)  # 63 mm/s demanded
    out = _run(reference)
    assert np.abs(np.diff(out) / T).max() <= V * (1 + 1e-12)
    assert np.abs(out).max() < 0.01


def test_synchronized_joints_arrive_together_in_proportion() -> None:
    position, velocity, last = np.zeros(3), np.zeros(3), np.zeros(3)
    target = np.array([0.02, 0.005, -0.01])
    limits = np.full(3, V), np.full(3, U)
    path = []
    for _ in range(3000):
        trajectory_synchronized(position, velocity, last, target, *limits, T, True)
        path.append(position.copy())
    path = np.array(path)
    ratio = path[:, 1:] / path[:, :1].clip(1e-12)
    moving = path[:, 0] > 1e-6
    np.testing.assert_allclose(ratio[moving], np.broadcast_to([0.25, -0.5], ratio[moving].shape), rtol=1e-6)
    done = [np.flatnonzero(np.abs(path[:, j] - target[j]) > 1e-12)[-1] for j in range(3)]
    assert max(done) - min(done) <= 1
    np.testing.assert_allclose(path[-1], target, atol=1e-15)


def test_unsynchronized_joints_each_go_their_fastest() -> None:
    position, velocity, last = np.zeros(2), np.zeros(2), np.zeros(2)
    target = np.array([0.02, 0.005])
    for _ in range(600):
        trajectory_synchronized(position, velocity, last, target, np.full(2, V), np.full(2, U), T, False)
    assert position[1] == pytest.approx(0.005, abs=1e-12)  # the short move is done
    assert position[0] < 0.02


@pytest.mark.parametrize('direction', [1.0, -1.0], ids=['forward', 'backward'])
def test_a_speed_limit_lowered_while_moving_is_reached_within_the_acceleration_limit(
        direction: float) -> None:
    """As the synchronized generator's scaled limits are lowered while a joint moves (a
    stop's braking target): backward it snapped to the new limit within a step."""
    tg = TrajectoryGenerator(V, U, T, (1,))
    tg.velocity[...] = direction * V
    tg.last_reference[...] = direction
    tg.speed_limit[...] = V / 4
    velocity = [tg.velocity[0]]
    for _ in range(400):
        tg.step([direction])
        velocity.append(tg.velocity[0])
    assert np.abs(np.diff(velocity)).max() <= U * T * (1 + 1e-9)
    assert velocity[-1] == pytest.approx(direction * V / 4, abs=1e-15)


def test_a_synchronized_joint_whose_share_falls_slows_at_its_own_limit() -> None:
    """A new reference close by for one joint lowers its synchronized speed limit far below
    its speed: it slows at its own acceleration limit (not the scaled one, which is near
    zero and would let it run on far past the reference), and never faster."""
    position, velocity = np.zeros(2), np.array([V, -V])
    last = np.array([0.5, -0.5])
    target = np.array([0.5, -0.001])
    speeds = [velocity.copy()]
    for _ in range(600):
        trajectory_synchronized(position, velocity, last, target, np.full(2, V), np.full(2, U), T, True)
        speeds.append(velocity.copy())
    change = np.abs(np.diff(np.array(speeds), axis=0))
    assert change.max() <= U * T * (1 + 1e-9)
    assert change[0, 1] == pytest.approx(U * T, rel=1e-9)  # at once, at the full limit


@pytest.mark.parametrize('synchronize', [True, False], ids=['synchronized', 'unsynchronized'])
def test_the_braking_target_is_reached_within_the_limits_without_overshoot(synchronize: bool) -> None:
    # Not all alike, but one ratio V/U, as in every model's joint_limits: with unequal ratios
    # the synchronized generator keeps the joints only roughly in proportion (braking_target).
    speed, accel = np.array([V, 2 * V, 0.5 * V]), np.array([U, 2 * U, 0.5 * U])
    position, velocity = np.array([0.01, -0.02, 0.0]), np.array([0.9 * V, -1.5 * V, 0.2 * V])
    target = braking_target(position, velocity, speed, accel, synchronize)
    last = target.copy()
    rows = [(position.copy(), velocity.copy())]
    for _ in range(1000):
        trajectory_synchronized(position, velocity, last, target, speed, accel, T, synchronize)
        rows.append((position.copy(), velocity.copy()))
    path, speeds = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
    assert (np.abs(np.diff(speeds, axis=0)) <= accel * T * (1 + 1e-9)).all()
    np.testing.assert_allclose(path[-1], target, rtol=0, atol=1e-15)
    beyond = (path - target) * np.sign(speeds[0])
    assert beyond.max() <= 1e-15  # no joint passes its target and comes back
    if synchronize:  # on the path: the joints arrive together, in proportion
        share = (path - path[0]) / (target - path[0])
        assert np.ptp(share, axis=1).max() < 0.01


def test_limits_must_be_positive() -> None:
    with pytest.raises(ValueError, match='must be > 0'):
        TrajectoryGenerator(0.0, U, T, (1,))
