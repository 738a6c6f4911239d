"""Trajectory generator: per-joint speed and acceleration limits, time-optimal, exact.

Jöhl et al.'s internal controller passes the joint references through a generator that
"limits the derivatives of its input signals, such that the input and output are identical
as long as the derivatives of the inputs respect the given limits" (after Biagiotti and
Zanasi). This is a discrete-time version of that filter, written for this project:

At step k the reference r_k arrives and its velocity is estimated as
ṙ = (r_k - r_{k-1})/T, clipped to ±V. With E = r_k - ṙ·T - x_{k-1} the error that remains if
the output moved at the reference's velocity, and w = v_k - ṙ the output's velocity
relative to the reference, the error evolves as E ← E - w·T. The generator picks the largest
w toward the reference from which it can still stop on it without overshoot, decelerating
by U·T per step: with W = |w|/(U·T) = n + f (n integer, 0 <= f < 1), the distance needed is
U·T²·(n(n+1)/2 + f(n+1)) <= |E|, solved in closed form. Then w is clipped so that
|v_k - v_{k-1}| <= U·T and |v_k| <= V, and x_k = x_{k-1} + v_k·T.

A reference that respects the limits and starts on the output gives w = 0 every step, so
the output equals the input (to rounding); a step is reached in minimum time (bang-bang
with the speed limit) and without overshoot.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from couch_sim.plant.kernels import trajectory_array, trajectory_follow


class TrajectoryGenerator:
    """Limits speed and acceleration of any number of signals, elementwise.

    The arithmetic is ``couch_sim.plant.kernels.trajectory_step``; the plant calls that directly
    inside its compiled step, this class serves everything else (and the tests).

    Args:
        speed_limit: V, per signal (broadcast to ``shape``), units/s.
        accel_limit: U, per signal, units/s².
        step_s: T, s.
        shape: the shape of the signals, e.g. (6,) or (n_plants, 6).
    """

    def __init__(
        self, speed_limit: npt.ArrayLike, accel_limit: npt.ArrayLike, step_s: float,
        shape: tuple[int, ...],
    ) -> None:
        self.speed_limit = np.broadcast_to(np.asarray(speed_limit, dtype=np.float64), shape).copy()
        self.accel_limit = np.broadcast_to(np.asarray(accel_limit, dtype=np.float64), shape).copy()
        if not ((self.speed_limit > 0.0).all() and (self.accel_limit > 0.0).all()):
            msg = 'trajectory limits must be > 0'
            raise ValueError(msg)
        self.step_s = float(step_s)
        self.position = np.zeros(shape)
        self.velocity = np.zeros(shape)
        self.last_reference = np.zeros(shape)

    def reset(self, position: npt.ArrayLike) -> None:
        """Put the output at rest at ``position``, taking it as the last reference too."""
        self.position[...] = position
        self.velocity[...] = 0.0
        self.last_reference[...] = position

    def step(self, reference: npt.ArrayLike) -> np.ndarray:
        """Advance one step toward ``reference``; return the output (a view, do not keep)."""
        r = np.ascontiguousarray(np.broadcast_to(np.asarray(reference, dtype=np.float64),
                                                 self.position.shape))
        trajectory_array(self.position.reshape(-1), self.velocity.reshape(-1),
                         self.last_reference.reshape(-1), r.reshape(-1),
                         self.speed_limit.reshape(-1), self.accel_limit.reshape(-1), self.step_s)
        return self.position

    def follow(self, references: npt.ArrayLike) -> np.ndarray:
        """``step`` through each of ``references`` (steps, *shape) in one compiled loop.

        Returns:
            The output after each step, (steps, *shape); the generator ends in the last
            step's state, as after as many calls of ``step``.
        """
        shape = self.position.shape
        r = np.ascontiguousarray(np.asarray(references, dtype=np.float64))
        if r.shape[1:] != shape:
            msg = f'references of shape (steps, {", ".join(map(str, shape))}) expected, got {r.shape}'
            raise ValueError(msg)
        out = np.empty(r.shape)
        m = self.position.size
        trajectory_follow(self.position.reshape(-1), self.velocity.reshape(-1),
                          self.last_reference.reshape(-1), r.reshape(-1, m),
                          self.speed_limit.reshape(-1), self.accel_limit.reshape(-1),
                          self.step_s, out.reshape(-1, m))
        return out
