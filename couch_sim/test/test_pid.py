"""PID: gains, filtered derivative, limit, anti-windup."""

from __future__ import annotations

import numpy as np
import pytest

from couch_sim.plant.pid import PID, filter_coefficient


def test_proportional_and_integral_action() -> None:
    pid = PID(2.0, 10.0, 0.0, 0.01, 1e9, 0.001, (1,))
    out = [pid.step([1.0])[0] for _ in range(1000)]
    assert out[0] == pytest.approx(2.0 + 10.0 * 0.001)
    assert out[-1] == pytest.approx(2.0 + 10.0 * 1.0, rel=1e-9)


def test_derivative_is_filtered() -> None:
    pid = PID(0.0, 0.0, 1.0, 0.01, 1e9, 0.001, (1,))
    first = pid.step([0.001])[0]  # a ramp of 1 /s
    out = [pid.step([0.001 * k])[0] for k in range(2, 200)]
    assert first == pytest.approx(filter_coefficient(0.01, 0.001) * 1.0)
    assert out[-1] == pytest.approx(1.0, rel=1e-6)


def test_output_is_limited_and_the_integrator_does_not_wind_up() -> None:
    pid = PID(1.0, 100.0, 0.0, 0.01, 5.0, 0.001, (1,))
    for _ in range(10000):  # 10 s of saturation
        assert pid.step([10.0])[0] == 5.0
    assert pid.integral[0] <= 5.0 + 1e-9
    # When the error reverses, the output leaves saturation at once.
    assert pid.step([-1.0])[0] < 5.0


def test_feedforward_adds_and_reset_clears() -> None:
    pid = PID(1.0, 1.0, 0.0, 0.01, 100.0, 0.001, (2,))
    np.testing.assert_allclose(pid.step([1.0, 0.0], [3.0, -3.0]), [1.0 + 0.001 + 3.0, -3.0])
    pid.reset()
    assert (pid.integral == 0.0).all()
