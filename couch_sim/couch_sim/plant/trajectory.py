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
|v_k - v_{k-1}| <= U·T and |v_k| <= V, and x_k = x_{k-1} + v_k·T. A velocity beyond V by more
than U·T (V lowered while moving, as the synchronized scale of a joint's limits is when the
reference changes) is brought back to it, in either direction, at the signal's own
acceleration limit (for a synchronized joint, its unscaled one): within the limit, and soon
enough that the joints keep their proportions. (It used to jump to V within a step when
moving backward: in the hexapod's vertical chirp 368 steps beyond the limit, up to 83 times.)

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


def braking_target(position: npt.ArrayLike, velocity: npt.ArrayLike, speed_limit: npt.ArrayLike,
                   accel_limit: npt.ArrayLike, synchronize: bool) -> np.ndarray:
    """Where a trajectory generator at ``position`` and ``velocity`` (..., m) comes to rest,
    braking within ``speed_limit`` and ``accel_limit`` (m,): the reference of a controlled
    stop.

    Unsynchronized, each signal brakes at its own limit: x + v·|v|/(2U).

    Synchronized (``trajectory_synchronized``), the signals of one couch brake together, in
    T_b = max_j(V_j/U_j) · max_k(|v_k|/V_k), each at the constant deceleration |v_j|/T_b,
    which is at most U_j: x + v·T_b/2. The synchronized generator scales signal j's limits by
    its share of the motion still to go, (|d_j|/V_j) / max_k(|d_k|/V_k) = r_j/r_max with
    r = |v|/V; the scaled acceleration limit U_j·r_j/r_max is then at least the deceleration
    V_j·r_j/T_b the stop needs, and for signals of one ratio V/U (every model's joint_limits)
    exactly that: each signal brakes at a constant deceleration along its straight line to
    the target, and all arrive together (the couch stops on its path). With the
    unsynchronized targets the scaled limits are below what each signal needs (for one ratio
    V/U, by the factor (r_j/r_max)²): the signals overshoot their targets and come back.

    With unequal ratios the synchronized generator keeps signals only roughly in proportion,
    on any move: one that arrives early gets the smallest scale, and a stop's can be left
    oscillating about its target by about U·T² (ratios 1 and 2/3: 0.1 µm, with no end).
    """
    x = np.asarray(position, dtype=np.float64)
    v = np.asarray(velocity, dtype=np.float64)
    speed = np.asarray(speed_limit, dtype=np.float64)
    accel = np.asarray(accel_limit, dtype=np.float64)
    target: np.ndarray
    if synchronize:
        braking_s = np.max(speed / accel) * np.max(np.abs(v) / speed, axis=-1, keepdims=True)
        target = x + 0.5 * v * braking_s
    else:
        target = x + v * np.abs(v) / (2.0 * accel)
    return target
