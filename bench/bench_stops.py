#!/usr/bin/env python3
"""Stops benchmark: how hard each kind of stop brakes the simulated couch, per model.

For each model (tilt_roll, hexapod, pps), with the joints synchronized (as packaged) and
not, the pure plant (``couch_sim.plant.core.Plant``: no ROS, simulated time, so the figures
are deterministic) drives a joint move at full speed and then, mid-move, applies each kind
of stop:

- ``stop``: a controlled stop (``Plant.stop``, the drive's ``/couch/drive/stop``);
- ``stop→reset N ms``: a stop and a reset N = 1, 10, 100 ms after it (``reset_mode``: the
  drive's reset that a new press of the enable sends);
- ``stop→reset→reference``: a stop, a reset 10 ms later and at once a new reference back to
  where the move began;
- ``halt``: decelerate and hold without leaving RUNNING (``Plant.halt``: a drive's arm that
  expired);
- ``halt→reference``: a halt and 100 ms later a new reference back to the start;
- ``e-stop``: the brakes at once (``Plant.estop``; reported, no target: a category 0 stop).

Per joint it measures the peak |measured joint acceleration| from the stop on, as the
change of the measured joint velocity per step (the mechanics' acceleration; for the
e-stop, whose brakes zero the velocity within the step, the velocity before it over one
step), relative to the joint's acceleration limit; target ≤ 1.1 for every kind but the
e-stop. The plain move (``move``: the ramp up to full speed, before any stop) is measured
the same way, for reference (no target: it shows what the drives do on any start from
rest). It also reports the time from the stop until every measured joint is at rest
(|v| ≤ 1 % of its speed limit from then on) and until the trajectory generator's output is.

Prints one JSON object (per model and synchronization, per kind: per-joint ratios, the
worst joint, times to rest; ``targets``: key → target, measured, met); ``--markdown FILE``
also writes the tables, in mm/s² (mrad/s² for rotations), and every target is printed to
stderr with PASS or FAIL. Exit status 1 if a target was missed.

    .venv/bin/python bench/bench_stops.py [--models NAME ...] [--synchronize both|on|off]
        [--kinds KIND ...] [--markdown FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from couch_kinematics.poses import pose_from_correction
from couch_sim.plant.core import Plant, PlantParameters, default_parameters

MODELS = ('tilt_roll', 'hexapod', 'pps')
#: Peak |measured joint acceleration| / the joint's acceleration limit, every kind but the e-stop.
TARGET_RATIO = 1.1
#: At rest: every joint's |velocity| at most this share of its speed limit.
REST_SHARE = 0.01
#: Simulated time recorded from the stop on, s (the return to the start included).
WINDOW_S = 5.0
#: The serial couches' joint moves: the share of 3 s at the speed limit per joint, with both
#: directions (a joint running backward brakes as one running forward must).
SERIAL_SHARES = np.array([1.0, -0.7, 0.5, -0.85, 0.4, -0.6])
#: The hexapod's move: the joints of this table-top pose (m, deg about x, y, z).
HEXAPOD_POSE = ([0.02, 0.08, 0.03], [1.0, -0.5, 1.5])
#: Reported without a target.
EXEMPT = ('move', 'estop')


class Recorder:
    """Steps the plant and keeps its measured and trajectory joint velocities, one row per
    step (and the first as it finds them)."""

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        self.velocity: list[np.ndarray] = [plant.joint_velocities[0].copy()]
        self.trajectory: list[np.ndarray] = [plant.trajectory_velocity[0].copy()]

    @property
    def steps(self) -> int:
        return len(self.velocity) - 1

    def run(self, steps: int) -> None:
        for _ in range(steps):
            self.plant.step()
            self.velocity.append(self.plant.joint_velocities[0].copy())
            self.trajectory.append(self.plant.trajectory_velocity[0].copy())


def _stop(plant: Plant, _recorder: Recorder) -> None:
    plant.stop()


def _reset_after(steps: int) -> Callable[[Plant, Recorder], None]:
    def apply(plant: Plant, recorder: Recorder) -> None:
        plant.stop()
        recorder.run(steps)
        plant.reset_mode()
    return apply


def _reset_and_back(plant: Plant, recorder: Recorder) -> None:
    plant.stop()
    recorder.run(10)
    plant.reset_mode()
    plant.set_joint_reference(np.zeros(6))


def _halt(plant: Plant, _recorder: Recorder) -> None:
    plant.halt()


def _halt_and_back(plant: Plant, recorder: Recorder) -> None:
    plant.halt()
    recorder.run(100)
    plant.set_joint_reference(np.zeros(6))


def _estop(plant: Plant, _recorder: Recorder) -> None:
    plant.estop()


#: kind → (label, what is done at the stop, stepping through the recorder).
KINDS: dict[str, tuple[str, Callable[[Plant, Recorder], None] | None]] = {
    'move': ('move (ramp up, no stop; reference)', None),
    'stop': ('stop', _stop),
    'stop_reset_1ms': ('stop→reset 1 ms', _reset_after(1)),
    'stop_reset_10ms': ('stop→reset 10 ms', _reset_after(10)),
    'stop_reset_100ms': ('stop→reset 100 ms', _reset_after(100)),
    'stop_reset_reference': ('stop→reset→reference', _reset_and_back),
    'halt': ('halt', _halt),
    'halt_reference': ('halt→reference', _halt_and_back),
    'estop': ('e-stop (no target)', _estop),
}


def _goal(plant: Plant) -> np.ndarray:
    if plant.params.model == 'hexapod':
        translation, degrees = HEXAPOD_POSE
        return plant.kinematics.inverse(pose_from_correction(translation, np.radians(degrees)))
    return SERIAL_SHARES * plant.params.speed_limit * 3.0


def _rest_s(velocity: np.ndarray, speed_limit: np.ndarray, step_s: float) -> float:
    """From the first row to the last row at which a joint still moves, s."""
    moving = np.flatnonzero((np.abs(velocity) > REST_SHARE * speed_limit).any(axis=1))
    return float(moving[-1] * step_s) if moving.size else 0.0


def measure(params: PlantParameters, kind: str) -> dict[str, Any]:
    """One move of ``params``' couch with the stop ``kind`` mid-move."""
    plant = Plant(params)
    step_s, speed, accel = params.step_s, params.speed_limit, params.accel_limit
    goal = _goal(plant)
    plant.set_joint_reference(goal)
    # Full speed: the command delay, the ramp, then 0.3 s at the speed limit.
    stop_steps = int(round((params.command_delay_s + float(np.max(speed / accel)) + 0.3) / step_s))
    label, apply = KINDS[kind]
    if apply is None:
        recorder = Recorder(plant)
        recorder.run(stop_steps)
        speed_share = float(np.max(np.abs(plant.trajectory_velocity[0]) / speed))
    else:
        plant.run(stop_steps)
        speed_share = float(np.max(np.abs(plant.trajectory_velocity[0]) / speed))
        recorder = Recorder(plant)
        apply(plant, recorder)
        recorder.run(int(round(WINDOW_S / step_s)) - recorder.steps)
    velocity, trajectory = np.array(recorder.velocity), np.array(recorder.trajectory)
    measured = np.abs(np.diff(velocity, axis=0)).max(axis=0) / step_s
    internal = np.abs(np.diff(trajectory, axis=0)).max(axis=0) / step_s
    ratios = measured / accel
    worst = int(np.argmax(ratios))
    unit = plant.kinematics.joint_units[worst]
    result: dict[str, Any] = {
        'label': label,
        'speed_at_stop_share': speed_share,
        'peak_ratio': float(ratios.max()),
        'peak_ratio_per_joint': [float(r) for r in ratios],
        'trajectory_peak_ratio': float((internal / accel).max()),
        'worst_joint': plant.joint_names[worst],
        'worst_joint_unit': unit,
        'worst_peak_per_s2': float(measured[worst]),
        'worst_limit_per_s2': float(accel[worst]),
    }
    if apply is not None:
        result['rest_s'] = _rest_s(velocity, speed, step_s)
        result['trajectory_rest_s'] = _rest_s(trajectory, speed, step_s)
    return result


def markdown(report: dict[str, Any]) -> str:
    lines = [f'Peak |measured joint acceleration| / limit (target ≤ {TARGET_RATIO:g}; none for '
             'the e-stop and the plain move); the worst joint\'s peak and limit in mm/s² '
             '(mrad/s² for rotations); time from the stop to rest (every |v| ≤ 1 % of its '
             'limit).', '']
    for name, runs in report['runs'].items():
        lines += [f'### {name}', '',
                  '| stop | speed at stop / limit | peak / limit | worst joint: peak / limit '
                  '| trajectory peak / limit | rest, s | trajectory at rest, s | target |',
                  '|---|---|---|---|---|---|---|---|']
        for kind, r in runs.items():
            scale = 'mrad/s²' if r['worst_joint_unit'] == 'rad' else 'mm/s²'
            met = 'none' if kind in EXEMPT else ('PASS' if r['peak_ratio'] <= TARGET_RATIO
                                                 else 'FAIL')
            rest = f'{r["rest_s"]:.3f}' if 'rest_s' in r else '—'
            tg_rest = f'{r["trajectory_rest_s"]:.3f}' if 'trajectory_rest_s' in r else '—'
            lines.append(
                f'| {r["label"]} | {r["speed_at_stop_share"]:.2f} | {r["peak_ratio"]:.2f} | '
                f'{r["worst_joint"]}: {r["worst_peak_per_s2"] * 1e3:.1f} / '
                f'{r["worst_limit_per_s2"] * 1e3:.1f} {scale} | '
                f'{r["trajectory_peak_ratio"]:.2f} | {rest} | {tg_rest} | {met} |')
        lines.append('')
    return '\n'.join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--models', nargs='+', choices=MODELS, default=list(MODELS))
    parser.add_argument('--synchronize', choices=('both', 'on', 'off'), default='both',
                        help='the trajectory generator synchronized (packaged), not, or both')
    parser.add_argument('--kinds', nargs='+', choices=list(KINDS), default=list(KINDS))
    parser.add_argument('--markdown', type=Path, help='also write the tables here')
    args = parser.parse_args()
    synchronized = {'both': (True, False), 'on': (True,), 'off': (False,)}[args.synchronize]
    report: dict[str, Any] = {'target_ratio': TARGET_RATIO, 'rest_share': REST_SHARE,
                              'runs': {}, 'targets': {}}
    for model in args.models:
        packaged = default_parameters(model)
        for synchronize in synchronized:
            params = packaged.with_values(synchronize=synchronize)
            name = f'{model}, {"synchronized" if synchronize else "unsynchronized"}'
            runs = {kind: measure(params, kind) for kind in args.kinds}
            report['runs'][name] = runs
            for kind, r in runs.items():
                if kind in EXEMPT:
                    continue
                key = f'{model}_{"sync" if synchronize else "nosync"}_{kind}_peak_ratio'
                report['targets'][key] = {'target': TARGET_RATIO, 'measured': r['peak_ratio'],
                                          'met': r['peak_ratio'] <= TARGET_RATIO}
    print(json.dumps(report, indent=2))
    if args.markdown:
        args.markdown.write_text(markdown(report) + '\n')
    for key, entry in report['targets'].items():
        verdict = 'PASS' if entry['met'] else 'FAIL'
        print(f'{verdict}  {key}: {entry["measured"]:.3f} (target ≤ {entry["target"]:g})',
              file=sys.stderr)
    return 0 if all(entry['met'] for entry in report['targets'].values()) else 1


if __name__ == '__main__':
    raise SystemExit(main())
