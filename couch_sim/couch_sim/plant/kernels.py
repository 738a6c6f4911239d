"""The plant's inner loops, compiled with numba.

The plant must step in well under 50 µs, and 100 plants at once in about 100 µs; in plain
numpy the per-call cost on 6-element arrays alone exceeds that. These kernels loop over
plants and joints in compiled code; ``couch_sim.plant.core`` owns the state arrays and calls them.

The hexapod's leg solution and Jacobian (``_legs``), rotation update (``_rotate``) and Newton
forward kinematics (``hexapod_refresh``) appear here a second time: the plant needs them
inside the compiled loop, and ``couch_kinematics`` stays numpy/scipy only by design.
``couch_sim/test/test_hexapod_paths.py`` checks that every path gives the same numbers over
the workspace.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

# ---------------------------------------------------------------- trajectory generator


@njit(cache=True)
def trajectory_step(position: float, velocity: float, last_reference: float, reference: float,
                    speed_limit: float, accel_limit: float, step_s: float) -> tuple[float, float]:
    """One step of the time-optimal speed/acceleration limiter (see ``couch_sim.plant.trajectory``).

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
    high = max(high, low)  # beyond the speed limit (limit lowered while moving): brake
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
            speed_limit[j] * scale, accel_limit[j] * scale, step_s)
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


# ---------------------------------------------------------------- hexapod legs


@njit(cache=True)
def _legs(rotation: np.ndarray, translation: np.ndarray, platform: np.ndarray,
          base: np.ndarray, slides: np.ndarray, lengths_sq: np.ndarray, sigma: np.ndarray,
          joints_out: np.ndarray, jacobian_out: np.ndarray) -> float:
    """Slider positions and du/dx at a pose; returns the smallest discriminant."""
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
    m = np.empty((3, 3))
    m[0, 0] = 1.0 + c1 * (w0 * w0 - a2)
    m[0, 1] = -s * w2 + c1 * w0 * w1
    m[0, 2] = s * w1 + c1 * w0 * w2
    m[1, 0] = s * w2 + c1 * w0 * w1
    m[1, 1] = 1.0 + c1 * (w1 * w1 - a2)
    m[1, 2] = -s * w0 + c1 * w1 * w2
    m[2, 0] = -s * w1 + c1 * w0 * w2
    m[2, 1] = s * w0 + c1 * w1 * w2
    m[2, 2] = 1.0 + c1 * (w2 * w2 - a2)
    for j in range(3):
        x0, x1, x2 = rotation[0, j], rotation[1, j], rotation[2, j]
        for i in range(3):
            rotation[i, j] = m[i, 0] * x0 + m[i, 1] * x1 + m[i, 2] * x2


@njit(cache=True)
def _solve6(a: np.ndarray, b: np.ndarray, out: np.ndarray, work: np.ndarray) -> None:
    """Solve a·x = b for 6x6 a by Gaussian elimination with partial pivoting (no allocation)."""
    work[:, :6] = a
    work[:, 6] = b
    for col in range(6):
        pivot = col
        for row in range(col + 1, 6):
            if abs(work[row, col]) > abs(work[pivot, col]):
                pivot = row
        if pivot != col:
            for k in range(7):
                work[col, k], work[pivot, k] = work[pivot, k], work[col, k]
        inv = 1.0 / work[col, col]
        for row in range(col + 1, 6):
            factor = work[row, col] * inv
            if factor != 0.0:
                for k in range(col, 7):
                    work[row, k] -= factor * work[col, k]
    for row in range(5, -1, -1):
        total = work[row, 6]
        for k in range(row + 1, 6):
            total -= work[row, k] * out[k]
        out[row] = total / work[row, row]


@njit(cache=True)
def _spd_inverse6(a: np.ndarray, out: np.ndarray, chol: np.ndarray) -> None:
    """Inverse of a symmetric positive definite 6x6 matrix through its Cholesky factor."""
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
    y = np.empty(6)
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


@njit(cache=True)
def _newton(joints: np.ndarray, rotation: np.ndarray, translation: np.ndarray,
            platform: np.ndarray, base: np.ndarray, slides: np.ndarray, lengths_sq: np.ndarray,
            sigma: np.ndarray, tolerance: float, max_iterations: int, u: np.ndarray,
            jac: np.ndarray, step: np.ndarray, work: np.ndarray) -> float:
    """Newton's forward kinematics of one couch from the pose (rotation, translation), in place.

    It stops once max |u(x) - joints| < ``tolerance`` and applies the correction from that
    residual too, which takes the pose from within J⁻¹·tolerance to rounding (as
    ``Hexapod.forward``). ``u``, ``jac``, ``step`` and ``work`` are working memory.

    Returns:
        The residual of the last iterate checked, m (inf if a leg has no solution).
    """
    residual = np.inf
    for _ in range(max_iterations):
        smallest = _legs(rotation, translation, platform, base, slides, lengths_sq, sigma, u, jac)
        residual = 0.0
        for i in range(6):
            u[i] -= joints[i]
            residual = _larger(residual, abs(u[i]))
        if smallest < 0.0:
            return np.inf
        _solve6(jac, u, step, work)
        translation[0] -= step[0]
        translation[1] -= step[1]
        translation[2] -= step[2]
        _rotate(rotation, -step[3], -step[4], -step[5])
        if residual < tolerance:
            break
    return residual


@njit(cache=True)
def hexapod_forward(joints: np.ndarray, rotation: np.ndarray, translation: np.ndarray,
                    platform: np.ndarray, base: np.ndarray, slides: np.ndarray,
                    lengths_sq: np.ndarray, sigma: np.ndarray, tolerance: float,
                    max_iterations: int) -> float:
    """The poses of n couches' joints (n, 6) by Newton from the seeds (rotation, translation).

    The seeds (n, 3, 3) and (n, 3) become the poses, in place.

    Returns:
        The largest residual of the couches' last iterates, m (inf if a leg has no solution).
    """
    u = np.empty(6)
    jac = np.empty((6, 6))
    step = np.empty(6)
    work = np.empty((6, 7))
    worst = 0.0
    for p in range(joints.shape[0]):
        worst = _larger(worst, _newton(joints[p], rotation[p], translation[p], platform, base,
                                       slides, lengths_sq, sigma, tolerance, max_iterations, u,
                                       jac, step, work))
    return worst


@njit(cache=True)
def hexapod_refresh(joints: np.ndarray, rotation: np.ndarray, translation: np.ndarray,
                    jacobian: np.ndarray, mass_inverse: np.ndarray, gravity_wrench: np.ndarray,
                    hinge: np.ndarray, platform: np.ndarray, base: np.ndarray, slides: np.ndarray,
                    lengths_sq: np.ndarray, sigma: np.ndarray, mass: float, cg: np.ndarray,
                    inertia: np.ndarray, slider_mass: float, gravity: float,
                    hinge_local: np.ndarray, twist: np.ndarray, elapsed_s: float,
                    tolerance: float, max_iterations: int, feedforward: np.ndarray) -> float:
    """Pose by Newton, then J, (M_p + ms·JᵀJ)⁻¹, W_g and the hinge, for all plants.

    Newton (``_newton``) starts from the last pose moved on by the platform twist (n, 6)
    over ``elapsed_s``, which is within a micrometre of the answer, so one iteration usually
    reaches ``tolerance``.

    It also computes the internal controller's gravity compensation at that pose: the
    slider forces ``feedforward`` (n, 6) that hold the couch at rest there, Jᵀ·F = -W_g
    (PD plus gravity compensation at the measured configuration, the classic scheme that is
    stable for any positive gains).

    Returns:
        The largest residual of the couches' last iterates, m (inf if a leg has no solution).
    """
    n = joints.shape[0]
    wrench = np.empty(6)
    jac_t = np.empty((6, 6))
    u = np.empty(6)
    jac = np.empty((6, 6))
    step = np.empty(6)
    work = np.empty((6, 7))
    work6 = np.empty((6, 6))
    c = np.empty(3)
    worst = 0.0
    for p in range(n):
        # Seed: the last pose moved on by the platform's velocity over the interval.
        translation[p, 0] += twist[p, 0] * elapsed_s
        translation[p, 1] += twist[p, 1] * elapsed_s
        translation[p, 2] += twist[p, 2] * elapsed_s
        _rotate(rotation[p], twist[p, 3] * elapsed_s, twist[p, 4] * elapsed_s, twist[p, 5] * elapsed_s)
        residual = _newton(joints[p], rotation[p], translation[p], platform, base, slides,
                           lengths_sq, sigma, tolerance, max_iterations, u, jac, step, work)
        worst = _larger(worst, residual)
        _legs(rotation[p], translation[p], platform, base, slides, lengths_sq, sigma, u, jacobian[p])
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
        _spd_inverse6(work6, mass_inverse[p], work[:, :6])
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
        _solve6(jac_t, wrench, feedforward[p], work)
    return worst


@njit(cache=True)
def _internal_controller(p: int, references: np.ndarray, feedforward: np.ndarray,
                         joints: np.ndarray, force: np.ndarray, tg_position: np.ndarray,
                         tg_velocity: np.ndarray, tg_last: np.ndarray, pid_state: np.ndarray,
                         speed_limit: np.ndarray, accel_limit: np.ndarray, kp: np.ndarray,
                         ki: np.ndarray, kd: np.ndarray, kv: np.ndarray, ka: np.ndarray,
                         alpha: float, force_limit: np.ndarray, step_s: float,
                         synchronize: bool, hold_while_moving: bool,
                         previous_velocity: np.ndarray) -> None:
    """Couch p's trajectory generator and PID + feedforward: fills force[p]."""
    for j in range(6):
        previous_velocity[j] = tg_velocity[p, j]
    trajectory_synchronized(tg_position[p], tg_velocity[p], tg_last[p], references[p],
                            speed_limit, accel_limit, step_s, synchronize)
    for j in range(6):
        ff = (feedforward[p, j] + kv[j] * tg_velocity[p, j]
              + ka[j] * (tg_velocity[p, j] - previous_velocity[j]) / step_s)
        force[p, j] = pid_step(tg_position[p, j] - joints[p, j], ff, pid_state[p, j], kp[j],
                               ki[j], kd[j], alpha, force_limit[j], step_s,
                               hold_while_moving and tg_velocity[p, j] != 0.0)


def _hexapod_step(references: np.ndarray, feedforward: np.ndarray, joints: np.ndarray,
                 velocity: np.ndarray, acceleration: np.ndarray, force: np.ndarray,
                 tg_position: np.ndarray, tg_velocity: np.ndarray, tg_last: np.ndarray,
                 pid_state: np.ndarray, phi: np.ndarray, phi_dot: np.ndarray,
                 platform_acceleration: np.ndarray, twist: np.ndarray, jacobian: np.ndarray,
                 mass_inverse: np.ndarray, gravity_wrench: np.ndarray, hinge: np.ndarray,
                 speed_limit: np.ndarray, accel_limit: np.ndarray, kp: np.ndarray,
                 ki: np.ndarray, kd: np.ndarray, kv: np.ndarray, ka: np.ndarray, alpha: float,
                 force_limit: np.ndarray, viscous: np.ndarray, coulomb: np.ndarray,
                 coulomb_velocity: float, ext: np.ndarray, step_s: float,
                 synchronize: bool, scratch: np.ndarray) -> None:
    """One step of n hexapods: trajectory generator, PID + feedforward, mechanics.

    The feedforward is the static load (``feedforward``) plus kv·v and ka·a of the
    trajectory generator's output (the packaged Protura fit uses kv on the side legs only).

    ``ext`` = [mass, cg distance, inertia, stiffness, residual stiffness, damping, play];
    ``scratch`` (n, 4, 6) is working memory, one slice per couch so that couches can be
    stepped in parallel.
    """
    n = joints.shape[0]
    e_mass, e_dist, e_inertia, e_k, e_k0, e_c, e_play = ext[0], ext[1], ext[2], ext[3], ext[4], ext[5], ext[6]
    for p in prange(n):
        net = scratch[p, 0]
        rhs = scratch[p, 1]
        xdd = scratch[p, 2]
        previous_velocity = scratch[p, 3]
        _internal_controller(p, references, feedforward, joints, force, tg_position,
                             tg_velocity, tg_last, pid_state, speed_limit, accel_limit, kp, ki,
                             kd, kv, ka, alpha, force_limit, step_s, synchronize, False,
                             previous_velocity)
        for j in range(6):
            v = velocity[p, j]
            net[j] = force[p, j] - viscous[j] * v - coulomb[j] * math.tanh(v / coulomb_velocity)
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
            joints[p, j] += velocity[p, j] * step_s
        phi_dot[p] += phi_dd * step_s
        phi[p] += phi_dot[p] * step_s


#: One couch or a few: a plain loop. Many: the same loop across the cores (numba prange;
#: not cached, since numba keys its cache by function, not by the parallel option).
hexapod_step = njit(cache=True)(_hexapod_step)
hexapod_step_parallel = njit(parallel=True)(_hexapod_step)


@njit(cache=True)
def serial_step(references: np.ndarray, feedforward: np.ndarray, joints: np.ndarray,
                velocity: np.ndarray, acceleration: np.ndarray, force: np.ndarray,
                tg_position: np.ndarray, tg_velocity: np.ndarray, tg_last: np.ndarray,
                pid_state: np.ndarray, speed_limit: np.ndarray, accel_limit: np.ndarray,
                kp: np.ndarray, ki: np.ndarray, kd: np.ndarray, kv: np.ndarray,
                ka: np.ndarray, alpha: float, force_limit: np.ndarray, viscous: np.ndarray,
                coulomb: np.ndarray,
                coulomb_velocity: float, joint_mass: np.ndarray, static_load: np.ndarray,
                step_s: float, synchronize: bool, hold_while_moving: bool) -> None:
    """One step of n serial couches (decoupled axes).

    With ``hold_while_moving`` the integrators hold while their joint's trajectory moves:
    the feedforward (static load, kv·v, ka·a) carries the motion, and the integrator only
    removes what is left at rest, so a move ends without the overshoot that the tracking
    lag would otherwise wind into it.
    """
    n = joints.shape[0]
    previous_velocity = np.empty(6)
    for p in range(n):
        _internal_controller(p, references, feedforward, joints, force, tg_position,
                             tg_velocity, tg_last, pid_state, speed_limit, accel_limit, kp, ki,
                             kd, kv, ka, alpha, force_limit, step_s, synchronize,
                             hold_while_moving, previous_velocity)
        for j in range(6):
            v = velocity[p, j]
            acc = (force[p, j] - viscous[j] * v - coulomb[j] * math.tanh(v / coulomb_velocity)
                   - static_load[j]) / joint_mass[j]
            acceleration[p, j] = acc
            velocity[p, j] = v + acc * step_s
            joints[p, j] += velocity[p, j] * step_s
