#!/usr/bin/env python3
"""Kinematics benchmark: single-pose IK and FK time per model, hexapod batch IK throughput.

Prints one JSON object. Times are the median of repeated runs over a fixed set of poses
inside each model's limits (seeded), in µs per call; batch throughput in poses per second.

    .venv/bin/python bench/bench_kinematics.py [--poses 2000] [--batch 200000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import numpy as np

from couch_kinematics.models import load_model
from couch_kinematics.poses import pose_from_correction

#: Pose boxes inside each model's limits: (translation half-range m, rotation half-range deg).
BOXES = {
    'tilt_roll': (0.05, (30.0, 4.5, 4.5)),
    'hexapod': (0.05, (3.0, 3.0, 3.0)),
    'pps': (0.2, (80.0, 2.5, 2.5)),
}
TARGETS = {'hexapod_ik_us': 30.0, 'hexapod_fk_us': 300.0, 'hexapod_batch_poses_per_s': 1e6}


def _poses(model: str, n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    t, r = BOXES[model]
    r_rad = np.radians(r)
    return [pose_from_correction(rng.uniform(-t, t, 3), rng.uniform(-r_rad, r_rad)) for _ in range(n)]


def _per_call_us(function, items: list, repeats: int) -> float:  # noqa: ANN001
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        for item in items:
            function(item)
        runs.append((time.perf_counter() - start) / len(items) * 1e6)
    return statistics.median(runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--poses', type=int, default=2000)
    parser.add_argument('--batch', type=int, default=200_000)
    parser.add_argument('--repeats', type=int, default=5)
    args = parser.parse_args()

    report: dict[str, object] = {'machine': platform.processor() or platform.machine(),
                                 'numpy': np.__version__, 'models': {}}
    for name in BOXES:
        model = load_model(name)
        poses = _poses(name, args.poses)
        joints = [model.inverse(p) for p in poses]
        report['models'][name] = {  # type: ignore[index]
            'ik_us': _per_call_us(model.inverse, poses, args.repeats),
            'fk_us': _per_call_us(model.forward, joints, args.repeats),
        }
    hexapod = load_model('hexapod')
    batch = np.stack(_poses('hexapod', args.batch, seed=1))
    rates = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        hexapod.inverse_batch(batch)
        rates.append(len(batch) / (time.perf_counter() - start))
    report['hexapod_batch'] = {'poses': len(batch), 'poses_per_s': statistics.median(rates)}
    measured = {
        'hexapod_ik_us': report['models']['hexapod']['ik_us'],  # type: ignore[index]
        'hexapod_fk_us': report['models']['hexapod']['fk_us'],  # type: ignore[index]
        'hexapod_batch_poses_per_s': report['hexapod_batch']['poses_per_s'],  # type: ignore[index]
    }
    report['targets'] = {
        key: {'target': target, 'measured': measured[key],
              'met': measured[key] >= target if key.endswith('per_s') else measured[key] <= target}
        for key, target in TARGETS.items()
    }
    print(json.dumps(report, indent=2))


if __name__ == '__main__':
    main()
