#!/usr/bin/env python3
"""Forecast cost in the controller's loop, and the offline evaluator's speed (issue 16).

1. The tracking controller of the controller node (``make_tracking`` with the node's
   defaults: the adaptive predictor and the response inverse), fed the 20-minute liver
   trace at its own 5 Hz and then its first minutes again (shifted on), so that the
   measured part has 20 minutes of history behind it; ticked at 100 Hz as the node ticks
   (each tick: the measurements due, the reference, the observation of a couch that answers
   with a first-order lag). Every tick is timed; reported for the ticks after 20 minutes:
   median, p99, p99.9 and max, and those with a measurement separately (they carry the
   predictor's update).
2. ``evaluate`` (couch_track's loop) on the 20-minute trace with prediction, 3D: the
   real-time factor.

    .venv/bin/python bench/bench_forecast.py [--extra-s 300] [--skip-offline]

Prints one JSON object; targets: forecast p99 <= 1 ms, offline real-time factor >= 50.
"""

from __future__ import annotations

import os

from couch_interfaces.environment import set_blas_default

# Before numpy loads: one BLAS thread, as in the controller node and couch_track (their
# entry points set the same default); a second thread spinning beside the loop costs it.
set_blas_default(os.environ)

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from couch_controller.tracking import TrackingOptions, make_tracking  # noqa: E402
from couch_sim.bags.traces import Trace, load_trace  # noqa: E402
from couch_sim.evaluation.evaluate import evaluate  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
TRACE = ROOT / 'data' / 'traces' / 'kim' / 'LiverTraj_RegularBreathing_robot_20min.txt'
ALL = ('lateral', 'longitudinal', 'vertical')
TICK_S = 0.01


def percentiles_us(values_ns: np.ndarray) -> dict[str, float]:
    us = values_ns / 1e3
    return {'median_us': float(np.median(us)), 'p99_us': float(np.percentile(us, 99)),
            'p999_us': float(np.percentile(us, 99.9)), 'max_us': float(us.max()),
            'count': int(us.size)}


def forecast_cost(trace: Trace, extra_s: float) -> dict[str, object]:
    t = trace.t_s - trace.t_s[0]
    period = float(t[-1] + np.median(np.diff(t)))
    again = t[t <= extra_s] + period
    times = np.concatenate([t, again])
    positions = np.concatenate([trace.position_m, trace.position_m[:again.size]])
    controller = make_tracking(TrackingOptions(directions=ALL))
    measured = np.eye(4)
    ticks = int(times[-1] / TICK_S)
    cost = np.empty(ticks, dtype=np.int64)
    carried = np.zeros(ticks, dtype=bool)
    nxt = 0
    for k in range(ticks):
        now = k * TICK_S
        start = time.perf_counter_ns()
        while nxt < times.size and times[nxt] <= now:
            controller.measurement(float(times[nxt]), positions[nxt])
            nxt += 1
            carried[k] = True
        if controller.last_measurement_s is not None:
            reference = controller.reference(now)
            controller.observe(now, reference, measured)
            # The couch: a first-order lag of 0.15 s toward the reference.
            measured[:3, 3] += (TICK_S / 0.15) * (reference[:3, 3] - measured[:3, 3])
        cost[k] = time.perf_counter_ns() - start
    after = np.arange(ticks) * TICK_S >= period
    return {
        'history_s_at_start_of_measurement': period,
        'measured_s': float(ticks * TICK_S - period),
        'all_ticks': percentiles_us(cost[after]),
        'ticks_with_a_measurement': percentiles_us(cost[after & carried]),
        'ticks_without': percentiles_us(cost[after & ~carried]),
        'target_p99_us': 1000.0,
        'met': bool(np.percentile(cost[after], 99) / 1e3 <= 1000.0),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--extra-s', type=float, default=300.0,
                        help='seconds measured after the first 20 minutes')
    parser.add_argument('--skip-offline', action='store_true')
    args = parser.parse_args()
    trace = load_trace(TRACE, 'kim')
    report: dict[str, object] = {'trace': TRACE.name, 'forecast': forecast_cost(trace, args.extra_s)}
    if not args.skip_offline:
        result = evaluate(trace, directions=ALL)
        report['offline'] = {'real_time_factor': result.real_time_factor,
                             'duration_s': trace.duration_s, 'reduction': result.reduction,
                             'target_real_time_factor': 50.0,
                             'met': result.real_time_factor >= 50.0}
    print(json.dumps(report, indent=2))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
