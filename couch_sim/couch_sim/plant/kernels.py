"""The plant's inner loops, compiled with numba.

The plant must step in well under 50 µs, and 100 plants at once in about 100 µs; in plain
numpy the per-call cost on 6-element arrays alone exceeds that. These kernels loop over
plants and joints in compiled code; ``couch_sim.plant.core`` and ``couch_sim.plant.mechanics``
own the state (as the records below) and call them. The run kernels (``hexapod_run``,
``serial_run``) take any number of steps in one call, the command delay, the e-stop and the
hexapod's refresh included: offline, ten steps per control tick, the Python around a
one-step call cost more than the step.

The hexapod's leg solution and Jacobian (``_legs``), rotation update (``_rotate``) and Newton
forward kinematics (``_newton``, in ``hexapod_refresh`` and ``hexapod_forward``) appear here a
second time: the plant needs them inside the compiled loop, and ``couch_kinematics`` stays
numpy/scipy only by design. ``couch_sim/test/test_hexapod_paths.py`` checks that every path
gives the same numbers over the workspace.

The kernels take their parameters and state as a few records, ``NamedTuple``s of arrays and
numbers (below; defined here, with the kernels, because numba's cache tracks this file
only). Numba types a record in Python at every call, about 3 µs each, more than a hexapod's
step; the plant therefore calls ``specialize``'s compiled function, which skips the typing.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numba
import numpy as np
from numba import njit, prange

# ---------------------------------------------------------------- trajectory generator


@njit(cache=True)
def trajectory_step(position: float, velocity: float, last_reference: float, reference: float,
                    speed_limit: float, accel_limit: float, step_s: float,
                    brake_limit: float = 0.0) -> tuple[float, float]:
    """One step of the time-optimal speed/acceleration limiter (see ``couch_sim.plant.trajectory``).

    ``brake_limit``: the deceleration back to a speed limit lowered while moving (the
    signal's own acceleration limit, when ``accel_limit`` is a synchronized share of it);
    never less than ``accel_limit``.

    Returns:
        (new position, new velocity).
    """
    ut = accel_limit * step_s
    ref_velocity = (reference - last_reference) / step_s
    ref_velocity = min(max(ref_velocity, -speed_limit), speed_limit)
    error = reference - ref_velocity * step_s - position
    g = abs(error) / (ut * step_s)
    n = math.floor((math.sqrt(8.0 * g + 1.0) - 1.0) * 0.5)
    f = min((g - 0.5 * n * (n + 1.0)) / (n + 1.0), 1.0)
    w_best = math.copysign((n + f) * ut, error) if error != 0.0 else 0.0
    relative = velocity - ref_velocity
    low = max(relative - ut, -speed_limit - ref_velocity)
    high = min(relative + ut, speed_limit - ref_velocity)
    if high < low:
        # Beyond the speed limit by more than U·T (the limit lowered while moving: the
        # synchronized scale fell): back toward it, in either direction, as fast as the
        # brake limit allows.
        bt = max(brake_limit, accel_limit) * step_s
        if relative - ut > speed_limit - ref_velocity:  # too fast forward
            low = high = max(relative - bt, speed_limit - ref_velocity)
        else:  # too fast backward
            low = high = min(relative + bt, -speed_limit - ref_velocity)
    new_velocity = ref_velocity + min(max(w_best, low), high)
    return position + new_velocity * step_s, new_velocity


@njit(cache=True)
def trajectory_array(position: np.ndarray, velocity: np.ndarray, last_reference: np.ndarray,
                     reference: np.ndarray, speed_limit: np.ndarray, accel_limit: np.ndarray,
                     step_s: float) -> None:
    """``trajectory_step`` over flat arrays, in place (last_reference becomes reference)."""
    for k in range(position.size):
        position[k], velocity[k] = trajectory_step(
            position[k], velocity[k], last_reference[k], reference[k],
            speed_limit[k], accel_limit[k], step_s)
        last_reference[k] = reference[k]


@njit(cache=True)
def trajectory_follow(position: np.ndarray, velocity: np.ndarray, last_reference: np.ndarray,
                      references: np.ndarray, speed_limit: np.ndarray, accel_limit: np.ndarray,
                      step_s: float, out: np.ndarray) -> None:
    """``trajectory_array`` once per row of ``references`` (steps, m): ``out[k]`` (steps, m)
    is the output after step k; the state arrays (m,) end in the last step's state.

    Here rather than with its user (the study's ideal couch) because numba's cache is
    invalidated by a change of this file only, and this inlines ``trajectory_step``.
    """
    for k in range(references.shape[0]):
        for j in range(references.shape[1]):
            position[j], velocity[j] = trajectory_step(
                position[j], velocity[j], last_reference[j], references[k, j],
                speed_limit[j], accel_limit[j], step_s)
            last_reference[j] = references[k, j]
            out[k, j] = position[j]


@njit(cache=True)
def trajectory_synchronized(position: np.ndarray, velocity: np.ndarray,
                            last_reference: np.ndarray, reference: np.ndarray,
                            speed_limit: np.ndarray, accel_limit: np.ndarray,
                            step_s: float, synchronize: bool) -> None:
    """One step of one couch's joints, in place; synchronized if ``synchronize``.

    While the output is on the reference and the reference respects every joint's limits,
    each joint follows it exactly. Otherwise, synchronized, each joint's limits are scaled
    by its share of the motion still to go, q_j = |r_j - x_j| / V_j relative to the largest,
    so that the joints reach the reference together and the couch moves along the
    commanded direction; unsynchronized joints with a high ratio to the platform motion
    would lag the others and distort the path (a vertical step would also swing the couch
    sideways). Each joint is then limited by ``trajectory_step``, so no limit is exceeded.
    """
    m = position.size
    tracking = True
    largest = 0.0
    for j in range(m):
        ref_velocity = (reference[j] - last_reference[j]) / step_s
        off = abs(reference[j] - ref_velocity * step_s - position[j])
        if (abs(ref_velocity) > speed_limit[j] * (1.0 + 1e-9)
                or abs(ref_velocity - velocity[j]) > accel_limit[j] * step_s * (1.0 + 1e-9)
                or off > 1e-12):
            tracking = False
        largest = max(largest, abs(reference[j] - position[j]) / speed_limit[j])
    for j in range(m):
        scale = 1.0
        if synchronize and not tracking and largest > 0.0:
            scale = max(abs(reference[j] - position[j]) / speed_limit[j] / largest, 1e-9)
        position[j], velocity[j] = trajectory_step(
            position[j], velocity[j], last_reference[j], reference[j],
            speed_limit[j] * scale, accel_limit[j] * scale, step_s, accel_limit[j])
        last_reference[j] = reference[j]


# ---------------------------------------------------------------- PID


@njit(cache=True)
def pid_step(error: float, feedforward: float, state: np.ndarray, kp: float, ki: float,
             kd: float, alpha: float, limit: float, step_s: float,
             hold_integral: bool = False) -> float:
    """One PID step with filtered derivative and conditional integration.

    ``state`` is [integral of ki·e, filtered de/dt, last error], updated in place. The
    integrator holds while saturated in the error's direction, and when ``hold_integral``.
    """
    state[1] += alpha * ((error - state[2]) / step_s - state[1])
    state[2] = error
    candidate = state[0] + ki * error * step_s
    raw = kp * error + candidate + kd * state[1] + feedforward
    out = min(max(raw, -limit), limit)
    if not hold_integral and not (out != raw and (raw > 0.0) == (error > 0.0)):
        state[0] = candidate  # integrate unless saturated in the error's direction
    return out


@njit(cache=True)
def pid_array(error: np.ndarray, feedforward: np.ndarray, state: np.ndarray, kp: np.ndarray,
              ki: np.ndarray, kd: np.ndarray, alpha: float, limit: np.ndarray, step_s: float,
              out: np.ndarray) -> None:
    """``pid_step`` over flat arrays; ``state`` has shape (size, 3)."""
    for k in range(error.size):
        out[k] = pid_step(error[k], feedforward[k], state[k], kp[k], ki[k], kd[k], alpha,
                          limit[k], step_s)


# ---------------------------------------------------------------- records


class ControllerParameters(NamedTuple):
    """The internal controller of a couch model: trajectory limits, PID gains, feedforward.

    The arrays are per joint, (6,), in the joints' units (m or rad): N or N·m for forces.
    """

    speed_limit: np.ndarray  # per s
    accel_limit: np.ndarray  # per s²
    kp: np.ndarray  # force per unit error
    ki: np.ndarray  # force per unit error·s
    kd: np.ndarray  # force per unit error/s
    kv: np.ndarray  # velocity feedforward, force per unit/s
    ka: np.ndarray  # acceleration feedforward, force per unit/s²
    force_limit: np.ndarray
    alpha: float  # coefficient of the derivative filter (``pid.filter_coefficient``)
    step_s: float
    synchronize: bool  # the joints of a couch keep their proportions when limited
    hold_while_moving: bool  # integrators hold while their joint's trajectory moves


class ControllerState(NamedTuple):
    """The trajectory generators' and PIDs' state of n couches."""

    position: np.ndarray  # (n, 6) the trajectory generator's output
    velocity: np.ndarray  # (n, 6)
    last_reference: np.ndarray  # (n, 6)
    pid: np.ndarray  # (n, 6, 3): [integral of ki·e, filtered de/dt, last error]


class JointArrays(NamedTuple):
    """The measured joints of n couches and their drive forces, (n, 6) each."""

    position: np.ndarray  # m or rad
    velocity: np.ndarray
    acceleration: np.ndarray
    force: np.ndarray  # N or N·m


class Friction(NamedTuple):
    """Viscous and (tanh-smoothed) Coulomb friction per joint."""

    viscous: np.ndarray  # (6,) N·s/m or N·m·s/rad
    coulomb: np.ndarray  # (6,) N or N·m
    coulomb_velocity: float  # velocity scale of the smoothing, m/s or rad/s


class SerialBody(NamedTuple):
    """The decoupled axes of a serial couch, and their feedforward."""

    mass: np.ndarray  # (6,) kg or kg·m²
    static_load: np.ndarray  # (6,) N or N·m
    feedforward: np.ndarray  # (n, 6) the static load, fed forward by each couch's PID


class HexapodLegs(NamedTuple):
    """The hexapod's legs (``couch_kinematics.hexapod.Hexapod``'s geometry)."""

    platform: np.ndarray  # (6, 3) platform joints at the zero pose, m
    base: np.ndarray  # (6, 3) base joints at u = 0, m
    slides: np.ndarray  # (6, 3) unit slide directions
    lengths_sq: np.ndarray  # (6,) squared leg lengths, m²
    sigma: np.ndarray  # (6,) the home branch's sign of each root


class HexapodBody(NamedTuple):
    """Platform plus patient as one rigid body, the sliders and gravity (table-top frame)."""

    mass: float  # kg
    cg: np.ndarray  # (3,) m
    inertia: np.ndarray  # (3, 3) about the CG, kg·m²
    slider_mass: float  # kg, each
    gravity: float  # m/s²
    hinge: np.ndarray  # (3,) the extension's hinge E, m


class ExtensionParameters(NamedTuple):
    """The platform–extension joint with play, and the extension."""

    mass: float  # kg
    cg_distance: float  # from the hinge toward +Y, m
    inertia: float  # about the hinge axis, kg·m²
    stiffness: float  # N·m/rad, beyond the play
    residual_stiffness: float  # N·m/rad, throughout
    damping: float  # N·m·s/rad
    play: float  # rad, full width of the dead zone


class PlatformArrays(NamedTuple):
    """The platforms of n hexapods: pose, velocity and what the refresh keeps current."""

    rotation: np.ndarray  # (n, 3, 3)
    translation: np.ndarray  # (n, 3) m
    twist: np.ndarray  # (n, 6) (ṫ, ω), integrated by the step
    acceleration: np.ndarray  # (n, 6) (ẗ, ω̇) of the last step
    jacobian: np.ndarray  # (n, 6, 6) du/dx
    mass_inverse: np.ndarray  # (n, 6, 6) (M_p + ms·JᵀJ)⁻¹
    gravity_wrench: np.ndarray  # (n, 6)
    hinge: np.ndarray  # (n, 3) the hinge E in iec_fixed, relative to the platform origin, m
    feedforward: np.ndarray  # (n, 6) gravity compensation at the measured pose, N
    phi: np.ndarray  # (n,) extension angle φ, rad
    phi_dot: np.ndarray  # (n,) rad/s


class Drives(NamedTuple):
    """The hexapod's leg drives: motor, play and transmission per leg, and their state.

    A leg whose ``stiffness`` is 0 has a rigid drive: its force acts on the slider as it
    is (today's plant, to the bit). Otherwise the drive force moves the motor (its
    reflected mass ``motor_mass``), which pushes the slider through a transmission with a
    dead band of full width ``play``: beyond it a spring ``stiffness`` and a damper
    ``damping`` (pushing only, never pulling the two apart), inside it nothing. The
    controller reads the slider (the base-leg joint, as in the paper).
    """

    stiffness: np.ndarray  # (6,) N/m; 0: rigid drive
    damping: np.ndarray  # (6,) N·s/m
    play: np.ndarray  # (6,) m, full width of the dead band
    motor_mass: np.ndarray  # (6,) kg
    position: np.ndarray  # (n, 6) the motors' positions, m (the slider's units)
    velocity: np.ndarray  # (n, 6) m/s


@njit(cache=True)
def transmitted_force(gap: float, gap_rate: float, stiffness: float, damping: float,
                      play: float) -> float:
    """The force a drive's transmission passes from motor to slider, N.

    Args:
        gap: motor position minus slider position, m.
        gap_rate: its rate, m/s.
        stiffness, damping, play: the transmission (``Drives``).

    Returns:
        0 within the dead band |gap| <= play/2; beyond it stiffness × (the gap beyond the
        band) + damping × gap_rate, but never of the other sign (the contact pushes only).
    """
    half = 0.5 * play
    if gap > half:
        return max(stiffness * (gap - half) + damping * gap_rate, 0.0)
    if gap < -half:
        return min(stiffness * (gap + half) + damping * gap_rate, 0.0)
    return 0.0


class RefreshSchedule(NamedTuple):
    """When and how the hexapod's run refreshes the kinematics (``hexapod_refresh``)."""

    every: int  # steps from one refresh to the next
    elapsed_s: float  # every × step_s, the interval the refresh's seed moves on by
    tolerance: float  # the forward kinematics' residual, m
    max_iterations: int  # Newton iterations before the forward kinematics give up


# ---------------------------------------------------------------- hexapod legs


@njit(cache=True)
def _legs(rotation: np.ndarray, translation: np.ndarray, legs: HexapodLegs,
          joints_out: np.ndarray, jacobian_out: np.ndarray) -> float:
    """Slider positions and du/dx at a pose; returns the smallest discriminant."""
    platform, base, slides, lengths_sq, sigma = legs
    smallest = np.inf
    for i in range(6):
        r0 = rotation[0, 0] * platform[i, 0] + rotation[0, 1] * platform[i, 1] + rotation[0, 2] * platform[i, 2]
        r1 = rotation[1, 0] * platform[i, 0] + rotation[1, 1] * platform[i, 1] + rotation[1, 2] * platform[i, 2]
        r2 = rotation[2, 0] * platform[i, 0] + rotation[2, 1] * platform[i, 1] + rotation[2, 2] * platform[i, 2]
        w0 = r0 + translation[0] - base[i, 0]
        w1 = r1 + translation[1] - base[i, 1]
        w2 = r2 + translation[2] - base[i, 2]
        wd = w0 * slides[i, 0] + w1 * slides[i, 1] + w2 * slides[i, 2]
        disc = wd * wd - (w0 * w0 + w1 * w1 + w2 * w2) + lengths_sq[i]
        smallest = min(smallest, disc)
        u = wd - sigma[i] * math.sqrt(max(disc, 0.0))
        joints_out[i] = u
        v0 = w0 - u * slides[i, 0]
        v1 = w1 - u * slides[i, 1]
        v2 = w2 - u * slides[i, 2]
        vd = v0 * slides[i, 0] + v1 * slides[i, 1] + v2 * slides[i, 2]
        # Out of reach (disc < 0) the leg is perpendicular to its slide and the row has no
        # meaning; the caller sees the negative discriminant (numba would raise
        # ZeroDivisionError, which is no PlantFault).
        s = 1.0 / vd if vd != 0.0 else math.inf
        jacobian_out[i, 0] = v0 * s
        jacobian_out[i, 1] = v1 * s
        jacobian_out[i, 2] = v2 * s
        jacobian_out[i, 3] = (r1 * v2 - r2 * v1) * s
        jacobian_out[i, 4] = (r2 * v0 - r0 * v2) * s
        jacobian_out[i, 5] = (r0 * v1 - r1 * v0) * s
    return smallest


@njit(cache=True)
def _rotate(rotation: np.ndarray, w0: float, w1: float, w2: float) -> None:
    """rotation ← exp([w]x)·rotation (Rodrigues), in place."""
    angle = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    if angle < 1e-300:
        return
    s = math.sin(angle) / angle
    c1 = (1.0 - math.cos(angle)) / (angle * angle)
    a2 = angle * angle
    # exp([w]x) = I + s·[w]x + c1·[w]x², with [w]x² = w wᵀ - |w|² I (locals: no allocation)
    m00, m01, m02 = 1.0 + c1 * (w0 * w0 - a2), -s * w2 + c1 * w0 * w1, s * w1 + c1 * w0 * w2
    m10, m11, m12 = s * w2 + c1 * w0 * w1, 1.0 + c1 * (w1 * w1 - a2), -s * w0 + c1 * w1 * w2
    m20, m21, m22 = -s * w1 + c1 * w0 * w2, s * w0 + c1 * w1 * w2, 1.0 + c1 * (w2 * w2 - a2)
    for j in range(3):
        x0, x1, x2 = rotation[0, j], rotation[1, j], rotation[2, j]
        rotation[0, j] = m00 * x0 + m01 * x1 + m02 * x2
        rotation[1, j] = m10 * x0 + m11 * x1 + m12 * x2
        rotation[2, j] = m20 * x0 + m21 * x1 + m22 * x2


@njit(cache=True)
def _solve6(a: np.ndarray, b: np.ndarray, out: np.ndarray, work: np.ndarray,
            pivots: np.ndarray) -> None:
    """Solve a·x = b for 6x6 a by Gaussian elimination with partial pivoting (no allocation).

    It keeps the factors for ``_resolve6``: U on and above the diagonal of ``work`` (6, 7),
    the multipliers below it, the row swaps in ``pivots`` (6,). Written out as loops (slice
    copies cost a third of it).
    """
    for i in range(6):
        for k in range(6):
            work[i, k] = a[i, k]
        work[i, 6] = b[i]
    for col in range(6):
        pivot = col
        largest = abs(work[col, col])
        for row in range(col + 1, 6):
            candidate = abs(work[row, col])
            if candidate > largest:
                pivot = row
                largest = candidate
        pivots[col] = pivot
        if pivot != col:
            for k in range(7):
                swapped = work[col, k]
                work[col, k] = work[pivot, k]
                work[pivot, k] = swapped
        inv = 1.0 / work[col, col]
        for row in range(col + 1, 6):
            factor = work[row, col] * inv
            if factor != 0.0:
                for k in range(col + 1, 7):
                    work[row, k] -= factor * work[col, k]
            work[row, col] = factor
    for row in range(5, -1, -1):
        total = work[row, 6]
        for k in range(row + 1, 6):
            total -= work[row, k] * out[k]
        out[row] = total / work[row, row]


@njit(cache=True)
def _resolve6(work: np.ndarray, pivots: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """Solve a·x = b with the factors of a that ``_solve6`` left (no elimination)."""
    for i in range(6):
        out[i] = b[i]
    # The row swaps first: the multipliers were swapped along with their rows by every later
    # swap (P·a = L·U).
    for col in range(6):
        pivot = pivots[col]
        if pivot != col:
            swapped = out[col]
            out[col] = out[pivot]
            out[pivot] = swapped
    for col in range(6):
        for row in range(col + 1, 6):
            factor = work[row, col]
            if factor != 0.0:
                out[row] -= factor * out[col]
    for row in range(5, -1, -1):
        total = out[row]
        for k in range(row + 1, 6):
            total -= work[row, k] * out[k]
        out[row] = total / work[row, row]


@njit(cache=True)
def _spd_inverse6(a: np.ndarray, out: np.ndarray, chol: np.ndarray, y: np.ndarray) -> None:
    """Inverse of a symmetric positive definite 6x6 matrix through its Cholesky factor.

    ``chol`` (6, 6) and ``y`` (6,) are working memory.
    """
    for i in range(6):
        for j in range(i + 1):
            total = a[i, j]
            for k in range(j):
                total -= chol[i, k] * chol[j, k]
            if i == j:
                chol[i, i] = math.sqrt(total)
            else:
                chol[i, j] = total / chol[j, j]
        for j in range(i + 1, 6):
            chol[i, j] = 0.0
    # out = L^-T L^-1, column by column: solve L y = e_c, then L^T x = y.
    for c in range(6):
        for i in range(6):
            total = 1.0 if i == c else 0.0
            for k in range(i):
                total -= chol[i, k] * y[k]
            y[i] = total / chol[i, i]
        for i in range(5, -1, -1):
            total = y[i]
            for k in range(i + 1, 6):
                total -= chol[k, i] * out[k, c]
            out[i, c] = total / chol[i, i]


@njit(cache=True)
def _larger(a: float, b: float) -> float:
    """max(a, b), but NaN if either is (max(0.0, nan) is 0.0): a NaN never converges."""
    if a != a or b != b:
        return math.nan
    return a if a >= b else b


# Inlined into its callers' loops over couches: a call counts references to the legs record's
# arrays (a tenth of a refresh).
@njit(cache=True, inline='always')
def _newton(joints: np.ndarray, rotation: np.ndarray, translation: np.ndarray, legs: HexapodLegs,
            tolerance: float, max_iterations: int, u: np.ndarray, jac: np.ndarray,
            step: np.ndarray, work: np.ndarray, pivots: np.ndarray) -> float:
    """Newton's forward kinematics of one couch from the pose (rotation, translation), in place.

    It stops once max |u(x) - joints| < ``tolerance`` and applies the correction from that
    residual too, which takes the pose from within J⁻¹·tolerance to rounding (as
    ``Hexapod.forward``). ``u``, ``jac``, ``step``, ``work`` and ``pivots`` are working
    memory; ``jac`` is left with du/dx at the last iterate checked.

    Returns:
        The residual of the last iterate checked, m (inf if a leg has no solution).
    """
    residual = np.inf
    factored = False
    for _ in range(max_iterations):
        smallest = _legs(rotation, translation, legs, u, jac)
        residual = 0.0
        for i in range(6):
            u[i] -= joints[i]
            residual = _larger(residual, abs(u[i]))
        if smallest < 0.0:
            return np.inf
        converged = residual < tolerance
        if converged and factored:
            # The last iterate's factors: the pose has moved less than a micrometre since,
            # and the correction is below 1e-11 m (as Hexapod.forward).
            _resolve6(work, pivots, u, step)
        else:
            _solve6(jac, u, step, work, pivots)
            factored = True
        translation[0] -= step[0]
        translation[1] -= step[1]
        translation[2] -= step[2]
        _rotate(rotation, -step[3], -step[4], -step[5])
        if converged:
            break
    return residual


@njit(cache=True)
def hexapod_forward(joints: np.ndarray, rotation: np.ndarray, translation: np.ndarray,
                    legs: HexapodLegs, tolerance: float, max_iterations: int) -> float:
    """The poses of n couches' joints (n, 6) by Newton from the seeds (rotation, translation).

    The seeds (n, 3, 3) and (n, 3) become the poses, in place.

    Returns:
        The largest residual of the couches' last iterates, m (inf if a leg has no solution).
    """
    u = np.empty(6)
    jac = np.empty((6, 6))
    step = np.empty(6)
    work = np.empty((6, 7))
    pivots = np.empty(6, dtype=np.int64)
    worst = 0.0
    for p in range(joints.shape[0]):
        worst = _larger(worst, _newton(joints[p], rotation[p], translation[p], legs, tolerance,
                                       max_iterations, u, jac, step, work, pivots))
    return worst


@njit(cache=True)
def hexapod_refresh(joints: np.ndarray, platform: PlatformArrays, legs: HexapodLegs,
                    body: HexapodBody, elapsed_s: float, tolerance: float,
                    max_iterations: int) -> float:
    """Pose by Newton, then J, (M_p + ms·JᵀJ)⁻¹, W_g and the hinge, for all plants.

    Newton (``_newton``) starts from the last pose moved on by the platform twist over
    ``elapsed_s``, which is within a micrometre of the answer, so one iteration usually
    reaches ``tolerance``.

    It also computes the internal controller's gravity compensation at that pose: the
    slider forces ``platform.feedforward`` that hold the couch at rest there, Jᵀ·F = -W_g
    (PD plus gravity compensation at the measured configuration, the classic scheme that is
    stable for any positive gains).

    Args:
        joints: the measured joints (n, 6), m.

    Returns:
        The largest residual of the couches' last iterates, m (inf if a leg has no solution).
    """
    rotation, translation, twist = platform.rotation, platform.translation, platform.twist
    jacobian, mass_inverse, gravity_wrench = platform.jacobian, platform.mass_inverse, platform.gravity_wrench
    hinge, feedforward = platform.hinge, platform.feedforward
    mass, cg, inertia, slider_mass, gravity, hinge_local = body
    n = joints.shape[0]
    wrench = np.empty(6)
    jac_t = np.empty((6, 6))
    u = np.empty(6)
    step = np.empty(6)
    work = np.empty((6, 7))
    pivots = np.empty(6, dtype=np.int64)
    work6 = np.empty((6, 6))
    c = np.empty(3)
    worst = 0.0
    for p in range(n):
        # Seed: the last pose moved on by the platform's velocity over the interval.
        translation[p, 0] += twist[p, 0] * elapsed_s
        translation[p, 1] += twist[p, 1] * elapsed_s
        translation[p, 2] += twist[p, 2] * elapsed_s
        _rotate(rotation[p], twist[p, 3] * elapsed_s, twist[p, 4] * elapsed_s, twist[p, 5] * elapsed_s)
        # du/dx at the last iterate checked, which the last correction moved by less than
        # 1e-11 m and rad: it is J at the pose to about 1e-11 of itself.
        residual = _newton(joints[p], rotation[p], translation[p], legs, tolerance,
                           max_iterations, u, jacobian[p], step, work, pivots)
        worst = _larger(worst, residual)
        # Spatial inertia about the platform origin (no temporaries: this runs for every
        # plant at every refresh): M = [[m I, -m[c]x], [m[c]x, R I_cg Rᵀ - m[c]x[c]x]].
        r = rotation[p]
        for a in range(3):
            c[a] = r[a, 0] * cg[0] + r[a, 1] * cg[1] + r[a, 2] * cg[2]
            hinge[p, a] = r[a, 0] * hinge_local[0] + r[a, 1] * hinge_local[1] + r[a, 2] * hinge_local[2]
        for a in range(3):
            for b in range(3):
                ri = 0.0
                for k in range(3):
                    ri += r[a, k] * (inertia[k, 0] * r[b, 0] + inertia[k, 1] * r[b, 1]
                                     + inertia[k, 2] * r[b, 2])
                # -[c]x[c]x = |c|² I - c cᵀ
                parallel = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2] if a == b else 0.0) - c[a] * c[b]
                work6[3 + a, 3 + b] = ri + mass * parallel
                work6[a, b] = mass if a == b else 0.0
        cx01, cx02, cx12 = -c[2], c[1], -c[0]
        cross = ((0.0, cx01, cx02), (-cx01, 0.0, cx12), (-cx02, -cx12, 0.0))
        for a in range(3):
            for b in range(3):
                work6[a, 3 + b] = -mass * cross[a][b]
                work6[3 + a, b] = mass * cross[a][b]
        j = jacobian[p]
        for a in range(6):
            for b in range(6):
                total = 0.0
                for k in range(6):
                    total += j[k, a] * j[k, b]
                work6[a, b] += slider_mass * total
        _spd_inverse6(work6, mass_inverse[p], work[:, :6], work[:, 6])
        weight_z = -mass * gravity
        gravity_wrench[p, 0] = 0.0
        gravity_wrench[p, 1] = 0.0
        gravity_wrench[p, 2] = weight_z
        gravity_wrench[p, 3] = c[1] * weight_z
        gravity_wrench[p, 4] = -c[0] * weight_z
        gravity_wrench[p, 5] = 0.0
        # Gravity compensation at the measured pose: the slider forces that hold the couch
        # at rest where it is, Jᵀ·F = -W_g. (At the trajectory generator's pose instead, the
        # loop would lose the geometric stiffness of the leg forces, ∂F/∂u, which here
        # reaches -47 kN/m, as much as kp, for combined rotations of 2°.)
        j = jacobian[p]
        for a in range(6):
            wrench[a] = -gravity_wrench[p, a]
            for b in range(6):
                jac_t[a, b] = j[b, a]
        _solve6(jac_t, wrench, feedforward[p], work, pivots)
    return worst


# Inlined into the run loops: a call would count references to every record array it gets
# (about 8 % of a hexapod's step).
@njit(cache=True, inline='always')
def _internal_controller(p: int, references: np.ndarray, joints: JointArrays,
                         control: ControllerState, controller: ControllerParameters,
                         feedforward: np.ndarray, previous_velocity: np.ndarray) -> None:
    """Couch p's trajectory generator and PID + feedforward: fills joints.force[p].

    The feedforward is ``feedforward`` (n, 6), the couch's static load, plus kv·v and ka·a of
    the trajectory generator's output.
    """
    # Fields taken out once (numba counts a reference for each access inside a loop).
    tg_position = control.position
    tg_velocity = control.velocity
    pid = control.pid
    position = joints.position
    force = joints.force
    kp, ki, kd = controller.kp, controller.ki, controller.kd
    kv, ka, force_limit = controller.kv, controller.ka, controller.force_limit
    alpha, step_s, hold = controller.alpha, controller.step_s, controller.hold_while_moving
    for j in range(6):
        previous_velocity[j] = tg_velocity[p, j]
    trajectory_synchronized(tg_position[p], tg_velocity[p], control.last_reference[p],
                            references[p], controller.speed_limit, controller.accel_limit,
                            step_s, controller.synchronize)
    for j in range(6):
        ff = (feedforward[p, j] + kv[j] * tg_velocity[p, j]
              + ka[j] * (tg_velocity[p, j] - previous_velocity[j]) / step_s)
        force[p, j] = pid_step(tg_position[p, j] - position[p, j], ff, pid[p, j], kp[j], ki[j],
                               kd[j], alpha, force_limit[j], step_s,
                               hold and tg_velocity[p, j] != 0.0)


# Inlined into the run loops, outside their loops over couches.
@njit(cache=True, inline='always')
def _delay(queue: np.ndarray, slot: int, reference: np.ndarray) -> int:
    """One step of the command delay: ``reference`` (n, 6) written to the ring ``queue``
    (delay + 1, n, 6) at ``slot``; returns the next slot, whose reference was written delay
    steps ago (with no delay, the one just written)."""
    for p in range(reference.shape[0]):
        for j in range(6):
            queue[slot, p, j] = reference[p, j]
    slot += 1
    if slot == queue.shape[0]:
        slot = 0
    return slot


def _hexapod_run(queue: np.ndarray, slot: int, reference: np.ndarray, steps: int,
                 braked: bool, countdown: int, joints: JointArrays, control: ControllerState,
                 platform: PlatformArrays, controller: ControllerParameters, friction: Friction,
                 extension: ExtensionParameters, drives: Drives, scratch: np.ndarray,
                 legs: HexapodLegs, body: HexapodBody, refresh: RefreshSchedule
                 ) -> tuple[int, int, int, float]:
    """``steps`` steps of n hexapods: command delay, trajectory generator, PID + feedforward,
    mechanics and, when ``countdown`` runs out, the refresh (``hexapod_refresh``).

    Each step writes ``reference`` (n, 6) into the delay ring ``queue`` at ``slot`` and
    follows the reference the ring's next slot holds (see ``_delay``). ``braked`` (the
    e-stop): the steps only zero the forces and move the ring on; the mechanics and their
    countdown stand still. The feedforward is the gravity compensation at the measured pose
    (``platform.feedforward``, kept current by the refresh) plus kv·v and ka·a of the
    trajectory generator's output (the packaged Protura fit uses kv on the side legs only).
    A leg with a drive of finite stiffness (``drives``) passes its force to the motor, and
    the slider gets what the transmission passes (``transmitted_force``); the braked steps
    hold the motors too. ``scratch`` (n, 4, 6) is working memory, one slice per couch so that couches can be
    stepped in parallel.

    Returns:
        (steps done, next slot, countdown, residual): all ``steps`` and a residual of 0.0,
        or, when a refresh's residual is not below ``refresh.tolerance`` (the couch left
        its workspace), the steps done before that one (the state is that step's, refresh
        included), the countdown as that step left it and the refresh's residual, m.
    """
    # The arrays are taken out of the records before the loop and one by one: numba's
    # parallel loop (0.68) loses writes through a record's fields, and to arrays taken out
    # by unpacking (``phi, phi_dot, ... = ...``; test_parallel_batch_equals_single_plants).
    position = joints.position
    velocity = joints.velocity
    acceleration = joints.acceleration
    force = joints.force
    phi = platform.phi
    phi_dot = platform.phi_dot
    twist = platform.twist
    hinge = platform.hinge
    jacobian = platform.jacobian
    mass_inverse = platform.mass_inverse
    gravity_wrench = platform.gravity_wrench
    platform_acceleration = platform.acceleration
    feedforward = platform.feedforward
    viscous, coulomb, coulomb_velocity = friction.viscous, friction.coulomb, friction.coulomb_velocity
    e_mass, e_dist, e_inertia = extension.mass, extension.cg_distance, extension.inertia
    e_k, e_k0, e_c = extension.stiffness, extension.residual_stiffness, extension.damping
    e_play = extension.play
    d_k, d_c, d_play, d_mass = drives.stiffness, drives.damping, drives.play, drives.motor_mass
    d_position = drives.position
    d_velocity = drives.velocity
    step_s = controller.step_s
    n = position.shape[0]
    for done in range(steps):
        slot = _delay(queue, slot, reference)
        if braked:
            for p in range(n):
                for j in range(6):
                    force[p, j] = 0.0  # the brakes hold the couch
            continue
        references = queue[slot]
        for p in prange(n):
            net = scratch[p, 0]
            rhs = scratch[p, 1]
            xdd = scratch[p, 2]
            previous_velocity = scratch[p, 3]
            _internal_controller(p, references, joints, control, controller, feedforward,
                                 previous_velocity)
            for j in range(6):
                v = velocity[p, j]
                drive = force[p, j]
                if d_k[j] > 0.0:
                    # The motor moves under the drive force less what it passes on (of the
                    # states at the step's start, as every force here); the slider gets that.
                    passed = transmitted_force(d_position[p, j] - position[p, j],
                                               d_velocity[p, j] - v, d_k[j], d_c[j], d_play[j])
                    d_velocity[p, j] += (drive - passed) / d_mass[j] * step_s
                    d_position[p, j] += d_velocity[p, j] * step_s
                    drive = passed
                net[j] = drive - viscous[j] * v - coulomb[j] * math.tanh(v / coulomb_velocity)
            f = phi[p]
            dead = math.copysign(max(abs(f) - 0.5 * e_play, 0.0), f)
            tau = e_k * dead + e_k0 * f + e_c * phi_dot[p]
            for a in range(6):
                total = gravity_wrench[p, a]
                for j in range(6):
                    total += jacobian[p, j, a] * net[j]
                rhs[a] = total
            rhs[3] += tau
            for a in range(6):
                total = 0.0
                for b in range(6):
                    total += mass_inverse[p, a, b] * rhs[b]
                xdd[a] = total
                platform_acceleration[p, a] = total
                twist[p, a] += total * step_s
            a_hinge_z = xdd[2] + xdd[3] * hinge[p, 1] - xdd[4] * hinge[p, 0]
            phi_dd = (-tau - e_mass * e_dist * a_hinge_z) / e_inertia - xdd[3]
            for j in range(6):
                total = 0.0
                for a in range(6):
                    total += jacobian[p, j, a] * xdd[a]
                acceleration[p, j] = total
                velocity[p, j] += total * step_s
                position[p, j] += velocity[p, j] * step_s
            phi_dot[p] += phi_dd * step_s
            phi[p] += phi_dot[p] * step_s
        countdown -= 1
        if countdown <= 0:
            residual = hexapod_refresh(position, platform, legs, body, refresh.elapsed_s,
                                       refresh.tolerance, refresh.max_iterations)
            if not residual <= refresh.tolerance:  # NaN too
                return done, slot, countdown, residual
            countdown = refresh.every
    return max(steps, 0), slot, countdown, 0.0


#: One couch or a few: plain loops. Many: each step's loop over the couches across the cores
#: (numba prange; not cached, since numba keys its cache by function, not by the parallel
#: option).
hexapod_run = njit(cache=True)(_hexapod_run)
hexapod_run_parallel = njit(parallel=True)(_hexapod_run)


@njit(cache=True)
def serial_run(queue: np.ndarray, slot: int, reference: np.ndarray, steps: int, braked: bool,
               joints: JointArrays, control: ControllerState, controller: ControllerParameters,
               friction: Friction, body: SerialBody) -> int:
    """``steps`` steps of n serial couches (decoupled axes), command delay and e-stop as
    ``hexapod_run``'s; returns the ring's next slot.

    With ``controller.hold_while_moving`` the integrators hold while their joint's
    trajectory moves: the feedforward (static load, kv·v, ka·a) carries the motion, and the
    integrator only removes what is left at rest, so a move ends without the overshoot that
    the tracking lag would otherwise wind into it.
    """
    viscous, coulomb, coulomb_velocity = friction
    joint_mass, static_load, feedforward = body
    position, velocity, acceleration, force = joints
    step_s = controller.step_s
    n = position.shape[0]
    previous_velocity = np.empty(6)
    for _ in range(steps):
        slot = _delay(queue, slot, reference)
        if braked:
            for p in range(n):
                for j in range(6):
                    force[p, j] = 0.0  # the brakes hold the couch
            continue
        references = queue[slot]
        for p in range(n):
            _internal_controller(p, references, joints, control, controller, feedforward,
                                 previous_velocity)
            for j in range(6):
                v = velocity[p, j]
                acc = (force[p, j] - viscous[j] * v - coulomb[j] * math.tanh(v / coulomb_velocity)
                       - static_load[j]) / joint_mass[j]
                acceleration[p, j] = acc
                velocity[p, j] = v + acc * step_s
                position[p, j] += velocity[p, j] * step_s
    return slot


def specialize(kernel: Any, *args: Any) -> Callable[..., Any]:
    """``kernel`` compiled (or loaded from numba's cache) for the types of ``args``, to be
    called without numba's dispatch.

    The dispatcher types every argument at every call, which for a record costs more than
    the arithmetic of a hexapod's step. Call the result only with arguments of the types
    of ``args`` (the same records, arrays of the same dtype, dimensions and layout): it
    does not check them.
    """
    signature = tuple(numba.typeof(arg) for arg in args)
    kernel.compile(signature)
    return kernel.get_overload(signature)
