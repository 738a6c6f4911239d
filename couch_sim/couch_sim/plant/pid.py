"""Independent PID loops with a filtered derivative and anti-windup, elementwise.

The derivative acts on the error through a first-order filter with time constant
``derivative_filter_s``; the output is limited to ±``output_limit`` and the integrator is
conditional (it does not integrate while the output is saturated in the direction the
error would push it), which keeps it from winding up during long saturations.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from couch_sim.plant.kernels import pid_array


class PID:
    """PID controllers for arrays of signals of one shape.

    The arithmetic is ``couch_sim.plant.kernels.pid_step`` (which the plant calls inside its
    compiled step); this class serves everything else and the tests.

    Args:
        kp, ki, kd: gains (output per unit error, per unit error·s, per unit error/s).
        derivative_filter_s: time constant of the derivative filter, s.
        output_limit: symmetric limit of the output.
        step_s: sample time, s.
        shape: shape of the signals.
    """

    def __init__(
        self, kp: npt.ArrayLike, ki: npt.ArrayLike, kd: npt.ArrayLike,
        derivative_filter_s: float, output_limit: npt.ArrayLike, step_s: float,
        shape: tuple[int, ...],
    ) -> None:
        def full(v: npt.ArrayLike) -> np.ndarray:
            return np.broadcast_to(np.asarray(v, dtype=np.float64), shape).reshape(-1).copy()

        self.kp, self.ki, self.kd = full(kp), full(ki), full(kd)
        self.output_limit = full(output_limit)
        self.step_s = float(step_s)
        self.alpha = filter_coefficient(derivative_filter_s, step_s)
        self.shape = shape
        self.state = np.zeros((int(np.prod(shape)), 3))  # [∫ki·e, filtered de/dt, last e]

    @property
    def integral(self) -> np.ndarray:
        """The integrator's value (in output units), shaped like the signals."""
        return self.state[:, 0].reshape(self.shape)

    def reset(self) -> None:
        """Clear the integrator and derivative state."""
        self.state[...] = 0.0

    def step(self, error: npt.ArrayLike, feedforward: npt.ArrayLike = 0.0) -> np.ndarray:
        """One step: the limited kp·e + ∫ki·e + kd·ė_filtered + feedforward."""
        e = np.ascontiguousarray(np.broadcast_to(np.asarray(error, dtype=np.float64), self.shape)).reshape(-1)
        ff = np.ascontiguousarray(np.broadcast_to(np.asarray(feedforward, dtype=np.float64), self.shape)).reshape(-1)
        out = np.empty(e.size)
        pid_array(e, ff, self.state, self.kp, self.ki, self.kd, self.alpha, self.output_limit,
                  self.step_s, out)
        return out.reshape(self.shape)


def filter_coefficient(time_constant_s: float, step_s: float) -> float:
    """Coefficient of the discrete first-order filter y += a·(x - y) for a time constant."""
    return step_s / (time_constant_s + step_s)
