#!/usr/bin/env python3
"""A glitching encoder, issue 31's matrix: where the couch ends, and what says why.

Runs every case of ``couch_sim.evaluation.glitches`` (the controller's core and the
simulated hexapod in simulated time, no ROS): glitches of 1, 10 and 50 mm on one joint or
all, for one frame, 0.1, 0.5 and 2 s, while holding, tracking a still tumour, and in a
correction requested before or during the glitch. Prints one line per case (the true
table top's distance from where it should be, the correction's result, the fault and how
long after the glitch began it came) and a summary; exits 1 if a case ends settled off
target, or off target without an encoder fault (the targets: 0.1 mm).

    .venv/bin/python bench/bench_glitches.py [--json]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time

from couch_sim.evaluation.glitches import (
    DURATIONS_S,
    ONE_FRAME,
    SITUATIONS,
    SIZES_M,
    TOLERANCE_M,
    run_case,
)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--json', action='store_true', help='print the cases as JSON')
    args = parser.parse_args()
    rows, bad = [], 0
    started = time.perf_counter()
    for situation, size_m, joints, duration_s in itertools.product(
            SITUATIONS, SIZES_M, ('one', 'all'), DURATIONS_S):
        o = run_case(situation, size_m, joints, duration_s)
        encoder = any(f.startswith('encoder fault: ') for f in o.faults)
        wrong = (any(off > TOLERANCE_M for off in o.settled_off_m)
                 or (o.final_m > TOLERANCE_M and not encoder))
        bad += wrong
        rows.append({'situation': situation, 'size_mm': size_m * 1e3, 'joints': joints,
                     'duration_s': duration_s, 'final_mm': round(o.final_m * 1e3, 4),
                     'result': o.results[-1] if o.results else None,
                     'encoder_fault': encoder, 'fault_after_s': o.fault_after_s,
                     'wrong': wrong})
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        for r in rows:
            length = 'one frame' if r['duration_s'] == ONE_FRAME else f"{r['duration_s']:g} s"
            fault = (f"encoder fault after {r['fault_after_s']:.3f} s" if r['encoder_fault']
                     else 'no fault')
            print(f"{r['situation']:<18} {r['size_mm']:>4g} mm {r['joints']:<3} {length:<9} "
                  f"ends {r['final_mm']:7.4f} mm off, {r['result'] or '-':<9} {fault}"
                  f"{'  WRONG' if r['wrong'] else ''}")
    faults = [r['fault_after_s'] for r in rows if r['encoder_fault'] and r['fault_after_s']]
    one_frame = [r for r in rows if r['duration_s'] == ONE_FRAME]
    print(f'{len(rows)} cases in {time.perf_counter() - started:.1f} s: {bad} wrong; '
          f'one-frame glitches: {sum(not r["encoder_fault"] for r in one_frame)} of '
          f'{len(one_frame)} without a fault, every correction among them settled on target: '
          f'{all(r["result"] in (None, "settled") and r["final_mm"] <= 0.1 for r in one_frame)}; '
          f'encoder faults {min(faults):.3f}-{max(faults):.3f} s after the glitch began',
          file=sys.stderr)
    return 1 if bad else 0


if __name__ == '__main__':
    raise SystemExit(main())
