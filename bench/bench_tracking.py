#!/usr/bin/env python3
"""Tracking benchmark: e_RMS reduction over the KIM liver traces, offline (couch_track's loop).

For each setting (predictor or none, tracked directions, imaging latency, imaging rate) and
each liver trace of ``data/traces/kim/`` it runs the offline evaluator (couch_sim.evaluation)
(trace → tracking controller → simulated Protura-type hexapod) and prints one JSON object:
per setting the per-trace e_RMS static and tracked (mm), the reductions, their median and
the target where one is set.

    .venv/bin/python bench/bench_tracking.py [--traces DIR] [--settings NAME ...] [--jobs 2]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np

from couch_sim.bags.traces import load_trace
from couch_sim.evaluation.evaluate import evaluate

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_TRACES = ROOT / 'data' / 'traces' / 'kim'
ALL = ('lateral', 'longitudinal', 'vertical')
PAPER = ('longitudinal', 'vertical')

#: name → (evaluate keyword arguments, target median reduction or None).
SETTINGS: dict[str, tuple[dict, float | None]] = {
    'paper_known_at_once': (dict(predict=False, directions=PAPER, imaging_rate_hz=100.0), None),
    'paper_hold_5hz': (dict(predict=False, directions=PAPER), None),
    'pattern_3d_latency_0': (dict(predictor='pattern', directions=ALL), 0.85),
    'pattern_3d_latency_0.2': (dict(predictor='pattern', directions=ALL, latency_s=0.2), 0.80),
    'ridge_3d_latency_0': (dict(predictor='ridge', directions=ALL), None),
    'ridge_3d_latency_0.2': (dict(predictor='ridge', directions=ALL, latency_s=0.2), None),
    'velocity_3d_latency_0.2': (dict(predictor='velocity', directions=ALL, latency_s=0.2), None),
    'hold_3d_latency_0.2': (dict(predict=False, directions=ALL, latency_s=0.2), None),
}


def run_one(job: tuple[str, str]) -> tuple[str, dict]:
    name, path = job
    kwargs, _ = SETTINGS[name]
    result = evaluate(load_trace(path, 'kim'), **kwargs)
    return name, result.summary()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--traces', type=Path, default=DEFAULT_TRACES)
    parser.add_argument('--settings', nargs='+', choices=sorted(SETTINGS), default=list(SETTINGS))
    parser.add_argument('--jobs', type=int, default=2)
    args = parser.parse_args()
    files = sorted(str(p) for p in args.traces.glob('LiverTraj_*.txt'))
    if not files:
        print(f'no LiverTraj_*.txt in {args.traces}', file=sys.stderr)
        return 2
    jobs = [(name, f) for name in args.settings for f in files]
    # Longest first, so that the 20-minute trace does not finish last on one core.
    jobs.sort(key=lambda j: -Path(j[1]).stat().st_size)
    started = time.perf_counter()
    with multiprocessing.Pool(args.jobs) as pool:
        results = pool.map(run_one, jobs, chunksize=1)
    report: dict = {'traces': [Path(f).stem for f in files], 'settings': {}}
    for name in args.settings:
        rows = sorted((r for n, r in results if n == name), key=lambda r: r['trace'])
        reductions = [r['reduction'] for r in rows]
        target = SETTINGS[name][1]
        median = float(np.median(reductions))
        report['settings'][name] = {
            'options': {k: (list(v) if isinstance(v, tuple) else v)
                        for k, v in SETTINGS[name][0].items()},
            'median_reduction': median,
            'target': target,
            'met': None if target is None else median >= target,
            'per_trace': [{k: r[k] for k in ('trace', 'e_rms_static_mm', 'e_rms_tracking_mm',
                                             'reduction', 'lag_estimate_s')} for r in rows],
        }
    report['wall_s'] = time.perf_counter() - started
    print(json.dumps(report, indent=2))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
