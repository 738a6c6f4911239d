"""The trajectory generator: exact within limits, limited and time-optimal otherwise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from couch_sim.plant.kernels import trajectory_synchronized
from couch_sim.plant.trajectory import TrajectoryGenerator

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


def test_limits_must_be_positive() -> None:
    with pytest.raises(ValueError, match='must be > 0'):
        TrajectoryGenerator(0.0, U, T, (1,))
