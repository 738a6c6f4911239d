"""``couch_fit_plant``: identify the parameters the paper does not give, against its figures.

Jöhl et al. identified the speed and acceleration limits from the chirps (20.09 mm/s,
72.93 mm/s², which the plant uses as they are), then the friction coefficients and PID
parameters, which they do not publish. This tool finds values that reproduce what they do
publish (``params/paper_figures.yaml``, each figure with the sentence it comes from), by
least squares on the full 200 s chirps of the paper (x, z and xz, 10 mm), the experiment
itself rather than a shortened one:

- Table 1's twelve means (platform and base-leg maximum speed and acceleration), each
  weighted by its standard deviation (1.3 mm/s and 4 mm/s² where the sd is smaller);
- the phase points of Fig. 7–9 (the 0.10 Hz ones to ±0.5°, the others, in the speed-limited
  range, to ±2°), the magnitude points to ±1 dB and the lateral peak of Fig. 10 to ±3 dB:
  the tolerances of issue 33's targets stand in for the sds the paper does not give;
- no overshoot of a 10 mm vertical step (the couch positions a patient);
- no loss elsewhere: the README's correction (4, −12, 6 mm; 1.5, 0.4, −0.6°) settled (the
  controller's rule: within 0.1 mm and 0.01° for 0.1 s) and a halt at full speed (a 60 mm
  sideways move, 2 s in) at rest (every joint under 0.1 mm/s) no later than the packaged
  plant's 2.54 s and 1.94 s (one-sided, per 0.25 s): the paper's figures alone let a fit
  trade them away (a Coulomb-friction optimum that creeps the last millimetres in).

Every residual is (simulation − paper) / scale, "in sds". Fitted, in log space within
physical bounds: kp, ki, kd (one for all legs: the paper's six PIDs are one design), the
viscous friction of leg 1, of leg 4 (the end legs, which slide laterally on guides of their
own), of the front side legs 2 and 6 and of the rear side legs 3 and 5, the Coulomb
friction of the end legs, of the front and of the rear side legs (its smoothing,
``coulomb_velocity_m_s``, is the file's), the play in the end legs' drives (a drive of
``DRIVE_STIFFNESS_N_M`` where the file's is rigid; none at 0) and the command delay (the
paper's implicit time delay; whole steps of 1 ms in the plant, so its finite-difference
step is wider).

The fit starts from the given parameters and from two other fixed points (``STARTS``:
deterministic, so the same command gives the same file) and keeps the best. The report
(Markdown) gives each figure's residual, the singular values of the weighted Jacobian at
the optimum (its conditioning) and the parameters the data do not pin down (those with the
largest share in the directions of the smallest singular values, and their standard
errors); a Bode plot shows the simulation against the paper's points.

    couch_fit_plant --out fitted.yaml --report report.md --plot bode.png [--params start.yaml]
                    [--max-evaluations 40] [--check] [--jobs 1]

``--check`` evaluates the given parameters only (no fit) and writes the report: the
reproduction table of doc/plant.md is ``couch_fit_plant --check --doc doc/plant.md``.
``--jobs`` runs the three chirps of an evaluation in that many processes (1: in this one,
for a machine shared with other work).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import multiprocessing
import os
import re
import sys
import textwrap
from collections.abc import Sequence
from importlib import resources
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt
import yaml
from scipy.optimize import least_squares

from couch_kinematics.poses import pose_from_correction, pose_residual
from couch_sim.plant.chirp import (
    DIRECTIONS,
    Chirp,
    ChirpRun,
    Direction,
    analyse,
    bode,
    local_derivatives,
    run_chirp,
)
from couch_sim.plant.core import Plant, PlantParameters, default_parameters

#: What --help says it does, and its example command line.
_SUMMARY = (
    'Identifies the plant parameters Jöhl et al. do not publish (PID gains, per-leg viscous '
    'and Coulomb friction) by least squares (several starts) against what they do publish '
    "(Table 1's maxima weighted by their sds, the Bode points of Fig. 7-10, the lateral "
    'peak), on the full 200 s chirps, and writes the parameter file and a report (residuals '
    'in sds, the Jacobian\'s conditioning, what the data do not pin down, a Bode plot). '
    'Deterministic.'
)
_EXAMPLE = 'couch_fit_plant --out fitted.yaml --report fit.md --plot fit.png --max-evaluations 40'


def load_paper_figures() -> dict[str, Any]:
    """The paper's figures (``params/paper_figures.yaml``)."""
    text = (resources.files('couch_sim.plant') / 'params' / 'paper_figures.yaml').read_text()
    data: dict[str, Any] = yaml.safe_load(text)
    return data


PAPER = load_paper_figures()
#: Table 1 (mean, sd) and the phases at 0.10 Hz, by direction (kept for their users).
PAPER_PHASE_DEG = {d: float(PAPER['phase_deg'][d][0][1]) for d in DIRECTIONS}
PAPER_SPEED_MM_S = {d: tuple(PAPER['table_1']['base_leg_speed_mm_s'][d]) for d in DIRECTIONS}
PAPER_ACCEL_MM_S2 = {d: tuple(PAPER['table_1']['base_leg_accel_mm_s2'][d]) for d in DIRECTIONS}
#: The smallest scale of a Table 1 residual (issue 33: where the paper's sd is smaller).
SD_FLOOR = {'speed': 1.3, 'accel': 4.0}
#: Scales of the Bode residuals (the targets' tolerances), deg and dB.
PHASE_SCALE_DEG = {'low': 0.5, 'high': 2.0}
MAGNITUDE_SCALE_DB = 1.0
LATERAL_SCALE_DB = 3.0
#: Lateral peak: searched over this band of the xz chirp, Hz.
LATERAL_BAND_HZ = (0.15, 0.6)


class Fitted(NamedTuple):
    """A fitted parameter: its name, the bounds of its value, and how to read it."""

    name: str
    low: float
    high: float


#: The fitted parameters, in this order (legs numbered 1-6 as the paper's).
FITTED = (
    Fitted('command_delay_s', 0.001, 0.2),
    Fitted('kp_n_m', 5e3, 5e5),
    Fitted('ki_n_m_s', 1.0, 2e5),
    Fitted('kd_n_s_m', 10.0, 5e4),
    Fitted('viscous_leg1_n_s_m', 100.0, 5e4),
    Fitted('viscous_leg4_n_s_m', 100.0, 5e4),
    Fitted('viscous_front_side_n_s_m', 100.0, 5e4),  # legs 2, 6
    Fitted('viscous_rear_side_n_s_m', 100.0, 5e4),  # legs 3, 5
    Fitted('coulomb_end_n', 0.1, 300.0),  # legs 1, 4
    Fitted('coulomb_front_side_n', 0.1, 300.0),  # legs 2, 6
    Fitted('coulomb_rear_side_n', 0.1, 300.0),  # legs 3, 5
    Fitted('play_end_m', 1e-6, 3e-3),  # legs 1, 4: full width of their drives' dead band
)
#: Leg indices (0-based) of each friction class.
LEG1, LEG4, FRONT_SIDE, REAR_SIDE = (0,), (3,), (1, 5), (2, 4)
END_LEGS = (0, 3)
#: The transmission stiffness an end leg's drive gets when the fit gives it play and its
#: file has a rigid drive (``drive_stiffness_n_m`` 0), N/m: the motor mass and damping are
#: the file's (``mechanics.motor_mass_kg``, ``drive_damping_n_s_m``).
DRIVE_STIFFNESS_N_M = 2e6

#: The other starting points (the given parameters are the first): Coulomb friction on the
#: side legs with rear side legs dragging more than the front ones and light end legs (what
#: separates the three lags, doc/plant.md), and per-leg viscous friction on the lateral
#: guides (the linear model's fit of the phases and the lateral peak), each with 0.5 mm of
#: play in the end legs' drives.
STARTS = (
    (0.005, 44000.0, 427.0, 6473.7, 8000.0, 5000.0, 2500.0, 5500.0, 0.37, 7.0, 7.0, 0.5e-3),
    (0.005, 34286.0, 427.0, 6473.7, 18556.0, 12641.0, 3919.0, 4135.0, 0.37, 0.37, 0.37, 0.5e-3),
)
#: The finite-difference steps of the log-parameters (the delay's covers a few steps, the
#: play's a fifth of itself).
DIFF_STEP = np.array([0.3] + [0.02] * 10 + [0.2])


def end_leg_drives(mech: dict[str, Any], play_m: float) -> dict[str, list[float]]:
    """The drive entries of a ``mechanics`` section with ``play_m`` of play on the end legs
    (and ``DRIVE_STIFFNESS_N_M`` where their drive is rigid)."""
    stiffness = np.broadcast_to(np.asarray(mech.get('drive_stiffness_n_m', 0.0), dtype=float),
                                (6,)).tolist()
    play = np.broadcast_to(np.asarray(mech.get('drive_play_m', 0.0), dtype=float), (6,)).tolist()
    for i in END_LEGS:
        stiffness[i] = stiffness[i] if stiffness[i] > 0.0 else DRIVE_STIFFNESS_N_M
        play[i] = play_m
    return {'drive_stiffness_n_m': stiffness, 'drive_play_m': play}


def get_values(params: PlantParameters) -> np.ndarray:
    """The fitted parameters' values in ``params`` (the order of ``FITTED``)."""
    mech = params.mechanics
    viscous = np.broadcast_to(np.asarray(mech['viscous_friction_n_s_m'], dtype=float), (6,))
    coulomb = np.broadcast_to(np.asarray(mech['coulomb_friction_n'], dtype=float), (6,))
    stiffness = np.broadcast_to(np.asarray(mech.get('drive_stiffness_n_m', 0.0), dtype=float), (6,))
    play = np.broadcast_to(np.asarray(mech.get('drive_play_m', 0.0), dtype=float), (6,))
    return np.array([params.command_delay_s, params.kp[0], params.ki[0], params.kd[0], viscous[0], viscous[3],
                     viscous[1], viscous[2], coulomb[0], coulomb[1], coulomb[2],
                     play[0] if stiffness[0] > 0.0 else 0.0], dtype=np.float64)


def with_values(params: PlantParameters, values: npt.ArrayLike) -> PlantParameters:
    """``params`` with the fitted parameters set to ``values`` (the order of ``FITTED``).

    A play above 0 gives the end legs a drive (``DRIVE_STIFFNESS_N_M`` where the file's is
    rigid); 0 leaves the file's drives as they are.
    """
    delay, kp, ki, kd, v1, v4, v_front, v_rear, c_end, c_front, c_rear, play = (
        float(v) for v in np.ravel(values))
    viscous = [v1, v_front, v_rear, v4, v_rear, v_front]
    coulomb = [c_end, c_front, c_rear, c_end, c_rear, c_front]
    mech = {**params.mechanics, 'viscous_friction_n_s_m': viscous, 'coulomb_friction_n': coulomb}
    if play > 0.0:
        mech.update(end_leg_drives(mech, play))
    full = lambda v: np.full(6, v)  # noqa: E731
    return params.with_values(command_delay_s=delay, kp=full(kp), ki=full(ki), kd=full(kd),
                              mechanics=mech)


# ---------------------------------------------------------------- experiments


def direction_metrics(params: PlantParameters, direction: Direction,
                      amplitude_m: float = 0.01) -> dict[str, float]:
    """Phase at 0.10 Hz and base-leg speed/acceleration maxima of one direction, on short
    runs (the tests' check): a 0.10 Hz sine, a 0.30 Hz one, and the chirp's 0.4 → 1 Hz end
    at the full chirp's sweep rate, where the maxima occur."""
    sine = Chirp(amplitude_m=amplitude_m, f0_hz=0.1, f1_hz=0.1 + 1e-12, duration_s=20.0)
    run = run_chirp(params, direction, sine)
    late = run.t_s > 10.0 - 1e-9
    trimmed = ChirpRun(run.direction, run.chirp, run.t_s[late], run.reference_m[late],
                       run.platform_m[late], run.joints_m[late], run.extension_rad[late],
                       run.real_time_factor)
    axis = 1 if direction == 'longitudinal' else 2
    _, phase = bode(trimmed, trimmed.platform_m[:, axis], np.array([0.1]), min_window_s=9.99,
                    centre_s=15.0)
    sine3 = Chirp(amplitude_m=amplitude_m, f0_hz=0.3, f1_hz=0.3 + 1e-12, duration_s=12.0)
    run3 = run_chirp(params, direction, sine3)
    mag3, _ = bode(run3, run3.platform_m[:, axis], np.array([0.3]), min_window_s=5.99,
                   centre_s=9.0)
    full = Chirp(amplitude_m=amplitude_m)
    tail = Chirp(amplitude_m=amplitude_m, f0_hz=0.4, f1_hz=1.0,
                 duration_s=full.time_of(1.0) - full.time_of(0.4))
    run = run_chirp(params, direction, tail)
    sample_s = float(run.t_s[1] - run.t_s[0])
    speed, accel = local_derivatives(run.joints_m, sample_s)
    edge = int(round(2.0 / sample_s))
    return {
        'phase_deg': float(phase[0]),
        'mag_db_0_3_hz': float(mag3[0]),
        'max_speed_mm_s': float(np.abs(speed[edge:-edge]).max() * 1e3),
        'max_accel_mm_s2': float(np.abs(accel[edge:-edge]).max() * 1e3),
    }


def step_overshoot_m(params: PlantParameters, height_m: float = 0.01) -> float:
    """Overshoot of the platform after a vertical step of ``height_m``, m (0 if none)."""
    plant = Plant(params)
    plant.set_pose_reference(pose_from_correction([0.0, 0.0, height_m], [0.0, 0.0, 0.0]))
    highest = 0.0
    for _ in range(400):
        plant.run(10)
        highest = max(highest, float(plant.platform_poses()[0, 2, 3]))
    return max(highest - height_m, 0.0)


#: The "no loss" response figures: the packaged plant's values, s, and their scale.
RESPONSE_LIMITS_S = {'settle_s': 2.54, 'halt_to_rest_s': 1.94}
RESPONSE_SCALE_S = 0.25
#: The README's correction: translation m, rotation rad.
README_CORRECTION = ((0.004, -0.012, 0.006), (math.radians(1.5), math.radians(0.4),
                                              math.radians(-0.6)))


def settle_s(params: PlantParameters, limit_s: float = 15.0) -> float:
    """When the README's correction, commanded at once as the joint goal (as the controller
    does), is settled: the platform pose of the measured joints within 0.1 mm and 0.01° of
    the target for 0.1 s (checked every 10 ms), s; ``limit_s`` if not by then."""
    plant = Plant(params)
    target = pose_from_correction(*README_CORRECTION)
    plant.set_joint_reference(plant.kinematics.inverse(target))
    since = None
    for k in range(1, int(round(limit_s / 0.01)) + 1):
        plant.run(10)
        t_s = 0.01 * k
        translation, rotation = pose_residual(target, plant.kinematics.forward(plant.joints[0]))
        if translation <= 1e-4 and rotation <= math.radians(0.01):
            since = t_s if since is None else since
            if t_s - since >= 0.1 - 1e-9:
                return since
        else:
            since = None
    return limit_s


def halt_to_rest_s(params: PlantParameters, limit_s: float = 15.0) -> float:
    """From a halt at full speed (a 60 mm sideways move, halted 2 s in) until every joint
    stays under 0.1 mm/s, s (``limit_s`` if it does not by then)."""
    plant = Plant(params)
    plant.set_pose_reference(pose_from_correction([0.06, 0.0, 0.0], [0.0, 0.0, 0.0]))
    plant.run(2000)
    plant.halt()
    last_moving = 0.0
    for k in range(1, int(round(limit_s / plant.params.step_s)) + 1):
        plant.step()
        if np.abs(plant.joint_velocities[0]).max() >= 1e-4:
            last_moving = k * plant.params.step_s
    return last_moving


def _frequencies() -> np.ndarray:
    """The Bode frequencies of the report: the paper's points and a log grid, Hz."""
    points = {round(f, 4) for d in DIRECTIONS for key in ('phase_deg', 'magnitude_db')
              for f, _ in PAPER[key][d]}
    grid = np.round(np.geomspace(0.02, 0.95, 48), 4)
    band = np.round(np.arange(LATERAL_BAND_HZ[0], LATERAL_BAND_HZ[1] + 1e-9, 0.01), 4)
    return np.array(sorted(points | set(grid.tolist()) | set(band.tolist())))


def chirp_report(params: PlantParameters, direction: Direction) -> dict[str, Any]:
    """``couch_chirp``'s analysis of the full 200 s chirp at the report's frequencies."""
    return analyse(run_chirp(params, direction, Chirp()), _frequencies())


def evaluate(params: PlantParameters, pool: Any = None) -> dict[str, Any]:
    """The three full chirps (in ``pool`` if given) and the step overshoot."""
    if pool is None:
        reports = [chirp_report(params, d) for d in DIRECTIONS]
    else:
        reports = pool.starmap(chirp_report, [(params, d) for d in DIRECTIONS])
    out: dict[str, Any] = dict(zip(DIRECTIONS, reports))
    out['step_overshoot_mm'] = step_overshoot_m(params) * 1e3
    out['response'] = {'settle_s': settle_s(params), 'halt_to_rest_s': halt_to_rest_s(params)}
    return out


# ---------------------------------------------------------------- figures


class Figure(NamedTuple):
    """One published figure against the simulation."""

    name: str
    paper: float
    simulated: float
    scale: float  # the residual's unit ("one sd")
    unit: str

    @property
    def residual(self) -> float:
        """(simulated − paper) / scale."""
        return (self.simulated - self.paper) / self.scale


def _at(report: dict[str, Any], key: str, field: str, f_hz: float) -> float:
    f = np.asarray(report[key]['f_hz'])
    return float(np.interp(f_hz, f, np.asarray(report[key][field])))


def lateral_peak(report: dict[str, Any]) -> tuple[float, float]:
    """(peak magnitude dB, its frequency Hz) of the lateral motion within LATERAL_BAND_HZ."""
    f = np.asarray(report['lateral_bode']['f_hz'])
    mag = np.asarray(report['lateral_bode']['mag_db'])
    inside = (f >= LATERAL_BAND_HZ[0]) & (f <= LATERAL_BAND_HZ[1])
    k = int(np.argmax(np.where(inside, mag, -np.inf)))
    return float(mag[k]), float(f[k])


def figures(evaluation: dict[str, Any]) -> list[Figure]:
    """Every published figure with its simulated value (the order is the residuals')."""
    out: list[Figure] = []
    table = PAPER['table_1']
    for key, part, field, floor, unit in (
            ('platform_speed_mm_s', 'platform', 'max_speed_mm_s', SD_FLOOR['speed'], 'mm/s'),
            ('platform_accel_mm_s2', 'platform', 'max_accel_mm_s2', SD_FLOOR['accel'], 'mm/s²'),
            ('base_leg_speed_mm_s', 'base_leg', 'max_speed_mm_s', SD_FLOOR['speed'], 'mm/s'),
            ('base_leg_accel_mm_s2', 'base_leg', 'max_accel_mm_s2', SD_FLOOR['accel'], 'mm/s²')):
        for d in DIRECTIONS:
            mean, sd = table[key][d]
            out.append(Figure(f'{part} max {field.split("_")[1]} {d}', float(mean),
                              float(evaluation[d][part][field]), max(float(sd), floor), unit))
    for d in DIRECTIONS:
        for f_hz, phase in PAPER['phase_deg'][d]:
            scale = PHASE_SCALE_DEG['low'] if f_hz <= 0.1 + 1e-9 else PHASE_SCALE_DEG['high']
            out.append(Figure(f'phase {d} {f_hz:.2f} Hz', float(phase),
                              _at(evaluation[d], 'bode', 'phase_deg', f_hz), scale, '°'))
        for f_hz, mag in PAPER['magnitude_db'][d]:
            out.append(Figure(f'magnitude {d} {f_hz:.2f} Hz', float(mag),
                              _at(evaluation[d], 'bode', 'mag_db', f_hz), MAGNITUDE_SCALE_DB,
                              'dB'))
    peak, _ = lateral_peak(evaluation['both'])
    out.append(Figure('lateral peak (xz)', float(PAPER['lateral_peak']['measurement']['mag_db']),
                      peak, LATERAL_SCALE_DB, 'dB'))
    return out


def residuals(evaluation: dict[str, Any]) -> np.ndarray:
    """Every figure's residual in sds, then the step overshoot beyond 0.02 mm (per 0.02 mm)
    and the response figures beyond the packaged plant's (per 0.25 s)."""
    r = [fig.residual for fig in figures(evaluation)]
    r.append(max(evaluation['step_overshoot_mm'] - 0.02, 0.0) / 0.02)
    for key, limit in RESPONSE_LIMITS_S.items():
        r.append(max(evaluation['response'][key] - limit, 0.0) / RESPONSE_SCALE_S)
    return np.array(r)


# ---------------------------------------------------------------- the fit


def _bounds() -> tuple[np.ndarray, np.ndarray]:
    return (np.log([p.low for p in FITTED]), np.log([p.high for p in FITTED]))


def fit(start: PlantParameters, max_evaluations: int, log: Any = sys.stderr,
        pool: Any = None, starts: Sequence[npt.ArrayLike] = STARTS) -> dict[str, Any]:
    """Least squares (scipy's trust-region reflective, on log-parameters, within ``FITTED``'s
    bounds) from ``start`` and each of ``starts``; the best of them, with its Jacobian."""
    low, high = _bounds()
    size = len(residuals(evaluate(start, pool)))

    def objective(x: np.ndarray) -> np.ndarray:
        try:
            return residuals(evaluate(with_values(start, np.exp(x)), pool))
        except Exception as err:  # noqa: BLE001 - an unstable candidate is just a bad one
            print(f'  candidate refused: {err}', file=log)
            return np.full(size, 1e3)

    runs = []
    for k, values in enumerate([get_values(start), *map(np.asarray, starts)]):
        x0 = np.clip(np.log(np.maximum(values, 1e-9)), low + 1e-9, high - 1e-9)
        result = least_squares(objective, x0, method='trf', diff_step=DIFF_STEP, x_scale=1.0,
                               bounds=(low, high), max_nfev=max_evaluations)
        cost = float((result.fun ** 2).sum())
        print(f'start {k}: cost {cost:.3f} after {result.nfev} evaluations: '
              + json.dumps(dict(zip((p.name for p in FITTED),
                                    (round(float(v), 4) for v in np.exp(result.x))))), file=log)
        log.flush()
        runs.append({'start': k, 'cost': cost, 'x': result.x, 'jac': result.jac,
                     'evaluations': int(result.nfev)})
    best = min(runs, key=lambda r: r['cost'])
    return {'best': best, 'runs': runs}


def conditioning(jac: np.ndarray) -> dict[str, Any]:
    """What the weighted Jacobian (residuals in sds against log-parameters) says.

    Returns the singular values, the condition number, each parameter's standard error
    (relative, from (JᵀJ)⁻¹ at unit residual variance) and the parameters the data do not
    pin down: a relative standard error above 0.5, or most of their weight in a singular
    direction weaker than 1e-3 of the strongest.
    """
    jac = np.asarray(jac, dtype=float)
    _, s, vt = np.linalg.svd(jac, full_matrices=False)
    weak = s < 1e-3 * s[0]
    covariance = vt.T @ np.diag(1.0 / np.maximum(s, 1e-12 * s[0]) ** 2) @ vt
    relative_error = np.sqrt(np.diag(covariance))
    loose = []
    for i, p in enumerate(FITTED):
        share = float((vt[weak, i] ** 2).sum())
        if relative_error[i] > 0.5 or share > 0.5:
            loose.append(p.name)
    return {'singular_values': s.tolist(), 'condition_number': float(s[0] / max(s[-1], 1e-300)),
            'relative_standard_error': dict(zip((p.name for p in FITTED),
                                                relative_error.tolist())),
            'not_pinned_down': loose}


# ---------------------------------------------------------------- outputs


def write_parameters(values: npt.ArrayLike, path: str, template: str | None = None) -> None:
    """The parameter file: the packaged (or ``template``) file with the fitted lines replaced,
    its comments kept."""
    if template is None:
        text = (resources.files('couch_sim.plant') / 'params' / 'hexapod.yaml').read_text()
    else:
        with open(template, encoding='utf-8') as f:
            text = f.read()
    delay, kp, ki, kd, v1, v4, v_front, v_rear, c_end, c_front, c_rear, play = (
        float(v) for v in np.ravel(values))
    viscous = [v1, v_front, v_rear, v4, v_rear, v_front]
    coulomb = [c_end, c_front, c_rear, c_end, c_rear, c_front]
    lists = lambda xs: '[' + ', '.join(f'{x:.6g}' for x in xs) + ']'  # noqa: E731
    drives = []
    if play > 0.0:
        mech = (yaml.safe_load(text) or {}).get('mechanics') or {}
        entries = end_leg_drives(mech, play)
        drives = [('drive_stiffness_n_m', lists(entries['drive_stiffness_n_m']),
                   'assumed: N/m, legs 1-6 (0: rigid drive)'),
                  ('drive_play_m', lists(entries['drive_play_m']), 'fit: m, legs 1-6')]
    for key, value, note in (
            ('command_delay_s', f'{round(delay, 3):g}', 'fit (couch_fit_plant): s'),
            ('kp', f'{kp:.6g}', 'fit (couch_fit_plant): N/m'),
            ('ki', f'{ki:.6g}', 'fit: N/(m s)'),
            ('kd', f'{kd:.6g}', 'fit: N s/m'),
            ('viscous_friction_n_s_m', lists(viscous), 'fit: legs 1-6'),
            ('coulomb_friction_n', lists(coulomb), 'fit: legs 1-6'), *drives):
        indent = '' if key == 'command_delay_s' else '  '
        pattern = re.compile(rf'^({indent}{key}:) [^\n]*$', re.MULTILINE)
        if not pattern.search(text):
            msg = f'parameter template has no line "{indent}{key}:"'
            raise ValueError(msg)
        text = pattern.sub(f'\\g<1> {value}  # {note}', text, count=1)
    with open(path, 'w', encoding='utf-8') as f:
        f.write(text)


def report_markdown(evaluation: dict[str, Any], outcome: dict[str, Any] | None,
                    values: npt.ArrayLike) -> str:
    """The report: every figure (paper, simulation, residual in sds), the fit's starts, the
    Jacobian's conditioning and what the data do not pin down."""
    lines = ['| figure | paper | simulation | residual (sds) | scale |', '|---|---|---|---|---|']
    figs = figures(evaluation)
    for fig in figs:
        lines.append(f'| {fig.name} | {fig.paper:.2f} {fig.unit} | {fig.simulated:.2f} {fig.unit} '
                     f'| {fig.residual:+.2f} | {fig.scale:g} {fig.unit} |')
    _, f_peak = lateral_peak(evaluation['both'])
    within = sum(abs(f.residual) <= 1.0 for f in figs[:12])
    out = ['## Reproduction of Jöhl et al. 2016 (full 200 s chirps, 10 mm)', '',
           *lines, '',
           f'Table 1 means within 1 sd: {within} of 12. Lateral peak at {f_peak:.2f} Hz '
           '(paper: 0.36 Hz). 10 mm vertical step overshoot: '
           f'{evaluation["step_overshoot_mm"]:.3f} mm. The README\'s correction settled after '
           f'{evaluation["response"]["settle_s"]:.2f} s (at most '
           f'{RESPONSE_LIMITS_S["settle_s"]} s), a halt at full speed at rest after '
           f'{evaluation["response"]["halt_to_rest_s"]:.2f} s (at most '
           f'{RESPONSE_LIMITS_S["halt_to_rest_s"]} s).', '',
           '## Parameters', '', '| parameter | value |', '|---|---|']
    out += [f'| {p.name} | {v:.6g} |' for p, v in zip(FITTED, np.ravel(values))]
    if outcome is not None:
        out += ['', '## Fit', '', '| start | evaluations | cost (sum of squared sds) |',
                '|---|---|---|']
        out += [f'| {r["start"]} | {r["evaluations"]} | {r["cost"]:.3f} |' for r in outcome['runs']]
        cond = conditioning(outcome['best']['jac'])
        out += ['', f'Condition number of the weighted Jacobian at the optimum: '
                f'{cond["condition_number"]:.3g} (singular values '
                + ', '.join(f'{s:.3g}' for s in cond['singular_values']) + ').', '',
                '| parameter | relative standard error |', '|---|---|']
        out += [f'| {k} | {v:.3g} |' for k, v in cond['relative_standard_error'].items()]
        out += ['', 'Not pinned down by the data: '
                + (', '.join(cond['not_pinned_down']) or 'none') + '.']
    return '\n'.join(out) + '\n'


def plot_bode(evaluation: dict[str, Any], path: str) -> None:
    """Bode plot: the three chirps (magnitude, phase) and the lateral motion, simulation
    against the paper's points."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 4, figsize=(16, 6), sharex=True)
    for col, d in enumerate(DIRECTIONS):
        data = evaluation[d]['bode']
        axes[0, col].semilogx(data['f_hz'], data['mag_db'], label='simulation')
        axes[1, col].semilogx(data['f_hz'], data['phase_deg'], label='simulation')
        f, m = zip(*PAPER['magnitude_db'][d])
        axes[0, col].semilogx(f, m, 'o', label='paper')
        f, p = zip(*PAPER['phase_deg'][d])
        axes[1, col].semilogx(f, p, 'o', label='paper')
        axes[0, col].set_title(f'{d} chirp')
        axes[0, col].set_ylim(-12, 3)
        axes[1, col].set_ylim(-120, 10)
    lateral = evaluation['both']['lateral_bode']
    axes[0, 3].semilogx(lateral['f_hz'], lateral['mag_db'], label='simulation')
    peak = PAPER['lateral_peak']
    axes[0, 3].semilogx([peak['measurement']['f_hz']], [peak['measurement']['mag_db']], 'o',
                        label='Protura')
    axes[0, 3].semilogx([peak['paper_model']['f_hz']], [peak['paper_model']['mag_db']], 's',
                        label="paper's model")
    axes[0, 3].set_title('lateral motion (xz chirp)')
    axes[0, 3].set_ylim(-40, 0)
    axes[1, 3].axis('off')
    for ax in axes.flat:
        ax.grid(True, which='both', linewidth=0.3)
    axes[0, 0].set_ylabel('magnitude (dB)')
    axes[1, 0].set_ylabel('phase (deg)')
    for ax in axes[1, :3]:
        ax.set_xlabel('frequency (Hz)')
    axes[0, 3].legend()
    axes[0, 0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


#: The markers of the reproduction section in doc/plant.md (``--doc``).
DOC_BEGIN, DOC_END = '<!-- reproduction:begin -->', '<!-- reproduction:end -->'


def replace_section(path: str, text: str) -> None:
    """Put ``text`` between ``DOC_BEGIN`` and ``DOC_END`` in the Markdown file ``path``
    (its headings one level down, under the file's own).

    Raises:
        ValueError: the file lacks a marker.
    """
    with open(path, encoding='utf-8') as f:
        doc = f.read()
    begin, end = doc.find(DOC_BEGIN), doc.find(DOC_END)
    if begin < 0 or end < begin:
        msg = f'{path}: expected {DOC_BEGIN} and after it {DOC_END}'
        raise ValueError(msg)
    body = text.replace('\n## ', '\n### ')
    body = '#' + body if body.startswith('## ') else body
    doc = doc[:begin + len(DOC_BEGIN)] + '\n' + body + doc[end:]
    with open(path, 'w', encoding='utf-8') as f:
        f.write(doc)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the fit (or only the check) and write the parameters, the report and the plot."""
    parser = argparse.ArgumentParser(
        prog='couch_fit_plant', description=textwrap.fill(_SUMMARY, 88),
        epilog=f'example:\n  {_EXAMPLE}', formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--params', help='starting parameter file (default: the packaged hexapod)')
    parser.add_argument('--out', help='parameter YAML to write (the fit\'s)')
    parser.add_argument('--report', help='Markdown report to write')
    parser.add_argument('--plot', help='Bode plot (PNG) to write')
    parser.add_argument('--max-evaluations', type=int, default=40,
                        help='cost evaluations per start at most (default: %(default)s)')
    parser.add_argument('--jobs', type=int, default=min(2, os.cpu_count() or 1),
                        help='processes for the three chirps (1: in this process; default: '
                        '%(default)s)')
    parser.add_argument('--check', action='store_true',
                        help='evaluate the parameters only, no fit')
    parser.add_argument('--doc', help='Markdown file whose section between '
                        f'{DOC_BEGIN} and {DOC_END} gets the report (doc/plant.md)')
    args = parser.parse_args(argv)
    if not args.check and not args.out:
        parser.error('--out is required unless --check')
    start = PlantParameters.load(args.params) if args.params else default_parameters('hexapod')
    if args.jobs < 1:
        parser.error(f'--jobs must be at least 1, got {args.jobs}')
    with (multiprocessing.Pool(args.jobs) if args.jobs > 1 else contextlib.nullcontext()) as pool:
        outcome = None
        values = get_values(start)
        if not args.check:
            outcome = fit(start, args.max_evaluations, pool=pool)
            values = np.exp(outcome['best']['x'])
        params = with_values(start, values)
        evaluation = evaluate(params, pool)
    if args.out:
        write_parameters(values, args.out, args.params)
    text = report_markdown(evaluation, outcome, values)
    if args.report:
        with open(args.report, 'w', encoding='utf-8') as f:
            f.write(text)
    if args.plot:
        plot_bode(evaluation, args.plot)
    if args.doc:
        replace_section(args.doc, text)
    print(text)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
