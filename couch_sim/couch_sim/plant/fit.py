"""``couch_fit_plant``: identify the parameters the paper does not give, against its figures.

Jöhl et al. identified the speed and acceleration limits from the chirps (20.09 mm/s,
72.93 mm/s², which the plant uses as they are), then the friction coefficients and PID
parameters. The paper publishes neither; this script finds values that reproduce what it
does publish, by least squares (scipy.optimize.least_squares on log-parameters):

- the phase at 0.10 Hz of each chirp direction: longitudinal -4.31°, vertical -6.65°,
  both -7.05° (weight 1 per degree);
- the maximum base-leg speed and acceleration of each chirp, Table 1's means (weights 1 per
  mm/s and 1 per 5 mm/s²), plus steep penalties beyond 70 % of the accepted bands
  (mean ± max(1.3 mm/s, 2 sd) and mean ± (2 sd + 2 mm/s²): 1 per 0.1 mm/s, 1 per 0.5 mm/s²);
- the magnitude at 0.30 Hz of the single directions within ±1 dB (1 per 0.2 dB beyond
  ±0.7 dB);
- no overshoot of a 10 mm vertical step (1 per 0.02 mm beyond 0.02 mm).

For speed each evaluation runs short experiments rather than three 200 s chirps: a 0.10 Hz
sine of the chirp's amplitude for the phase, a 0.30 Hz one for the magnitude, and the
chirp's last part (0.4 → 1 Hz at the full chirp's sweep rate, 121 s), where the maxima
occur. ``couch_chirp`` then checks the result on the full chirps. Fitted, within physical
bounds: the command delay, PID gains, the Coulomb friction, the viscous friction of the side
legs and of the end legs 1 and 4 (which slide laterally on guides of their own; the paper
singles them out), and a velocity feedforward on the side legs. Masses stay as assumed (a
free platform mass runs off to a few kg).

    couch_fit_plant --out fitted.yaml [--params start.yaml] [--max-evaluations 80]

Reproducible: the experiments are deterministic and the fit starts from the given (default:
the packaged) parameters. The packaged values (``params/hexapod_fit_result.yaml`` holds
their short-experiment figures) came from successive runs: from hand-set values (delay
0.09 s, kp 1.2e5, ki 1e5, kd 1.2e4, viscous 300 N·s/m, Coulomb 15 N) to a point that met
everything but the longitudinal and combined accelerations; 80 evaluations with the band
penalties from there. When the internal controller's gravity compensation moved from the
trajectory generator's pose to the measured pose (see couch_sim.plant.kernels.hexapod_refresh),
the phases came together, and a scan of kp, the side legs' velocity feedforward and the
delay on the short experiments, checked on the full chirps, gave the packaged kp 44 000 N/m,
no feedforward and 5 ms. The fit's weighted cost is not the acceptance test: a run from the
packaged values may trade inside the bands (its penalties start at 70 % of them); check any
new result with ``couch_chirp``.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import sys
import textwrap
from collections.abc import Sequence
from typing import Any

import numpy as np
import yaml
from scipy.optimize import least_squares

from couch_kinematics.poses import pose_from_correction
from couch_sim.plant.chirp import (
    DIRECTIONS,
    Chirp,
    ChirpRun,
    Direction,
    bode,
    local_derivatives,
    run_chirp,
)
from couch_sim.plant.core import Plant, PlantParameters, default_parameters

#: What --help says it does, and its example command line.
_SUMMARY = (
    'Identifies the plant parameters Jöhl et al. do not publish (command delay, PID gains, '
    'friction, feedforward) by least squares against what they do publish (chirp phases at '
    "0.10 Hz, Table 1's base-leg speed and acceleration maxima, magnitudes at 0.30 Hz, no "
    'step overshoot), on short deterministic experiments, and writes the fitted parameters '
    'as YAML. Check a result with couch_chirp.'
)
_EXAMPLE = 'couch_fit_plant --out fitted.yaml --max-evaluations 80'

#: The paper's figures: Bode phase at 0.10 Hz (deg), Table 1 base-leg maxima (mm/s, mm/s²).
PAPER_PHASE_DEG = {'longitudinal': -4.31, 'vertical': -6.65, 'both': -7.05}
PAPER_SPEED_MM_S = {'longitudinal': (20.09, 1.28), 'vertical': (19.37, 1.29), 'both': (18.79, 0.29)}
PAPER_ACCEL_MM_S2 = {'longitudinal': (56.18, 4.78), 'vertical': (72.93, 6.16), 'both': (55.80, 4.13)}

#: Fitted parameters, in this order.
FITTED = ('command_delay_s', 'kp', 'ki', 'kd', 'viscous_friction_side_n_s_m',
          'viscous_friction_end_n_s_m', 'coulomb_friction_n', 'velocity_feedforward_side_n_s_m')
#: Physical bounds of the fitted parameters (the fit stays inside them).
BOUNDS = ((0.0, 0.3), (1e3, 1e7), (1.0, 1e7), (10.0, 1e6), (10.0, 2e4), (10.0, 2e4), (0.1, 500.0),
          (1.0, 5e3))
END_LEGS = (0, 3)  # legs 1 and 4


def get_values(params: PlantParameters) -> np.ndarray:
    """The fitted parameters' current values."""
    mech = params.mechanics
    viscous = np.broadcast_to(np.asarray(mech['viscous_friction_n_s_m'], dtype=float), (6,))
    coulomb = np.broadcast_to(np.asarray(mech['coulomb_friction_n'], dtype=float), (6,))
    return np.array([params.command_delay_s, params.kp[0], params.ki[0], params.kd[0],
                     viscous[1], viscous[0], coulomb[0], params.kv[1]], dtype=np.float64)


def with_values(params: PlantParameters, values: Sequence[float]) -> PlantParameters:
    """``params`` with the fitted parameters set to ``values``."""
    delay, kp, ki, kd, viscous_side, viscous_end, coulomb, kv_side = (float(v) for v in values)
    viscous = [viscous_end if i in END_LEGS else viscous_side for i in range(6)]
    kv = np.array([0.0 if i in END_LEGS else kv_side for i in range(6)])
    mech = {**params.mechanics, 'viscous_friction_n_s_m': viscous, 'coulomb_friction_n': coulomb}
    full = lambda v: np.full(6, v)  # noqa: E731
    return params.with_values(command_delay_s=delay, kp=full(kp), ki=full(ki), kd=full(kd),
                              kv=kv, mechanics=mech)


def direction_metrics(params: PlantParameters, direction: Direction,
                      amplitude_m: float = 0.01) -> dict[str, float]:
    """Phase at 0.10 Hz and base-leg speed/acceleration maxima of one direction."""
    # A 0.10 Hz sine for 20 s; the phase from its last 10 s (the first 10 s settle).
    sine = Chirp(amplitude_m=amplitude_m, f0_hz=0.1, f1_hz=0.1 + 1e-12, duration_s=20.0)
    run = run_chirp(params, direction, sine)
    late = run.t_s > 10.0 - 1e-9
    trimmed = ChirpRun(run.direction, run.chirp, run.t_s[late], run.reference_m[late],
                       run.platform_m[late], run.joints_m[late], run.extension_rad[late],
                       run.real_time_factor)
    axis = 1 if direction == 'longitudinal' else 2
    _, phase = bode(trimmed, trimmed.platform_m[:, axis], np.array([0.1]), min_window_s=9.99,
                    centre_s=15.0)
    # A 0.30 Hz sine: the magnitude must stay within ±1 dB there (single directions).
    sine3 = Chirp(amplitude_m=amplitude_m, f0_hz=0.3, f1_hz=0.3 + 1e-12, duration_s=12.0)
    run3 = run_chirp(params, direction, sine3)
    mag3, _ = bode(run3, run3.platform_m[:, axis], np.array([0.3]), min_window_s=5.99,
                   centre_s=9.0)
    # The end of the chirp, where the maxima are: 0.4 -> 1 Hz at the full chirp's sweep rate
    # (a faster sweep changes the measured maxima by a few mm/s²).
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
    for _ in range(4000):
        plant.step()
        highest = max(highest, float(plant.platform_poses()[0, 2, 3]))
    return max(highest - height_m, 0.0)


def quick_metrics(params: PlantParameters, pool: Any = None) -> dict[str, dict[str, float]]:
    """``direction_metrics`` of the three directions (in a process pool if given), and the
    overshoot of a 10 mm vertical step."""
    if pool is None:
        results = [direction_metrics(params, d) for d in DIRECTIONS]
    else:
        results = pool.starmap(direction_metrics, [(params, d) for d in DIRECTIONS])
    metrics: dict[str, dict[str, float]] = dict(zip(DIRECTIONS, results))
    metrics['step'] = {'overshoot_mm': step_overshoot_m(params) * 1e3}
    return metrics


def speed_band_mm_s(direction: str) -> float:
    """Half-width of the accepted band around Table 1's maximum base-leg speed, mm/s."""
    return max(1.3, 2.0 * PAPER_SPEED_MM_S[direction][1])


def accel_band_mm_s2(direction: str) -> float:
    """Half-width of the accepted band around Table 1's maximum base-leg acceleration."""
    return 2.0 * PAPER_ACCEL_MM_S2[direction][1] + 2.0


def _beyond(value: float, band: float) -> float:
    """How far |value| exceeds ``band`` (0 inside)."""
    return max(abs(value) - band, 0.0)


def residuals(metrics: dict[str, dict[str, float]]) -> np.ndarray:
    """Weighted misfits to the paper's figures (deg, mm/s, 5 mm/s², 0.02 mm of overshoot),
    plus steep penalties for leaving 70 % of the accepted bands (speed, acceleration)."""
    out = []
    for d in DIRECTIONS:
        m = metrics[d]
        speed_error = m['max_speed_mm_s'] - PAPER_SPEED_MM_S[d][0]
        accel_error = m['max_accel_mm_s2'] - PAPER_ACCEL_MM_S2[d][0]
        out += [m['phase_deg'] - PAPER_PHASE_DEG[d], speed_error, accel_error / 5.0,
                _beyond(speed_error, 0.7 * speed_band_mm_s(d)) / 0.1,
                _beyond(accel_error, 0.7 * accel_band_mm_s2(d)) / 0.5]
        if d != 'both':  # within ±1 dB up to 0.3 Hz: 1 per 0.2 dB beyond ±0.7 dB
            out.append(max(abs(m['mag_db_0_3_hz']) - 0.7, 0.0) / 0.2)
    out.append(max(metrics['step']['overshoot_mm'] - 0.02, 0.0) / 0.02)
    return np.array(out)


def cost(metrics: dict[str, dict[str, float]]) -> float:
    """Sum of squared weighted misfits."""
    return float((residuals(metrics) ** 2).sum())


def fit(start: PlantParameters, max_evaluations: int, log: Any = sys.stderr,
        pool: Any = None) -> tuple[PlantParameters, dict]:
    """Least squares (scipy, trust region) on log-parameters from ``start``."""
    x0 = np.log(np.maximum(get_values(start), 1e-6))  # a zero delay sits on its bound
    best: dict[str, Any] = {'cost': math.inf, 'x': x0, 'metrics': {}}

    def objective(x: np.ndarray) -> np.ndarray:
        try:
            metrics = quick_metrics(with_values(start, np.exp(x)), pool)
        except Exception as err:  # noqa: BLE001 - an unstable candidate is just a bad one
            print(f'  candidate refused: {err}', file=log)
            return np.full(18, 1e3)
        r = residuals(metrics)
        value = float((r**2).sum())
        if value < best['cost']:
            best.update(cost=value, x=x.copy(), metrics=metrics)
            print(f'  cost {value:9.3f}  ' + json.dumps(
                {d: {k: round(v, 2) for k, v in m.items()} for d, m in metrics.items()}), file=log)
            log.flush()
        return r

    low = np.log([max(b[0], 1e-6) for b in BOUNDS])
    high = np.log([b[1] for b in BOUNDS])
    least_squares(objective, np.clip(x0, low + 1e-9, high - 1e-9), method='trf', diff_step=0.05,
                  max_nfev=max_evaluations, x_scale=1.0, bounds=(low, high))
    return with_values(start, np.exp(best['x'])), best


def main(argv: Sequence[str] | None = None) -> int:
    """Run the fit and write the fitted values as YAML."""
    parser = argparse.ArgumentParser(
        prog='couch_fit_plant', description=textwrap.fill(_SUMMARY, 88),
        epilog=f'example:\n  {_EXAMPLE}', formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--params', help='starting parameter file (default: the packaged hexapod)')
    parser.add_argument('--out', required=True, help='YAML file for the fitted values')
    parser.add_argument('--max-evaluations', type=int, default=60,
                        help='cost evaluations at most (default: %(default)s)')
    args = parser.parse_args(argv)
    start = PlantParameters.load(args.params) if args.params else default_parameters('hexapod')
    with multiprocessing.Pool(min(2, os.cpu_count() or 1)) as pool:
        params, best = fit(start, args.max_evaluations, pool=pool)
    values = dict(zip(FITTED, (float(v) for v in get_values(params))))
    with open(args.out, 'w') as f:
        yaml.safe_dump({'fitted': values, 'cost': float(best['cost']),
                        'metrics': best['metrics']}, f, sort_keys=False)
    print(json.dumps({'fitted': values, 'cost': best['cost']}, indent=2))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
