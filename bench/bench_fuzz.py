#!/usr/bin/env python3
"""The adversarial fuzzer, the long form: ``couch_fuzz --start`` for minutes per phase.

Starts ``couch_plant`` and ``couch_controller`` (PPS) through ``couch_fuzz --start`` (with
a second controller under a room key of its own, and once per phase one of the operator's
controller's name) and lets it send its seeded plan of malformed and implausible input,
arms of the drive among it, for ``--phase-s`` in each phase (disabled: the couch must hold
within 1 µm and the drive must never be armed; enabled: it must stay within the tracking
envelope, armed by the operator's controller only), then prints one JSON object: the inputs
tried in all and by kind, per phase the largest motion seen, the drive's arming and the
verdict, the refusals the nodes reported, and pass or fail with the reasons. The test suite
runs the short form (``test/adversarial/test_fuzz.py``).

    .venv/bin/python bench/bench_fuzz.py [--phase-s 120] [--seed 1] [--model pps]

Exit status: couch_fuzz's (0 pass, 1 a violation).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--phase-s', type=float, default=120.0, help='length of each phase, s')
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--model', default='pps')
    args = parser.parse_args()
    fuzz = Path(sys.executable).parent / 'couch_fuzz'
    with tempfile.TemporaryDirectory(prefix='couch-fuzz-') as scratch:
        summary_path = Path(scratch) / 'summary.json'
        started = time.monotonic()
        done = subprocess.run([str(fuzz), '--start', '--model', args.model, '--seed',
                               str(args.seed), '--duration-s', str(args.phase_s), '--json',
                               str(summary_path)], cwd=ROOT, capture_output=True, text=True,
                              timeout=3 * args.phase_s + 600, check=False)
        wall_s = time.monotonic() - started
        if not summary_path.exists():
            print(done.stdout[-3000:] + done.stderr[-3000:], file=sys.stderr)
            return 1
        summary = json.loads(summary_path.read_text())
    phases = {}
    for name, phase in summary['phases'].items():
        phases[name] = {
            'inputs': phase['total'],
            'bursts': phase['bursts'],
            'largest_joint_motion': phase['largest_joint_motion'],
            'largest_table_top_translation_m': phase['largest_table_top_translation_m'],
            'tracking_started': phase['tracking_started'],
            'plant_joint_states': phase['plant_joint_states'],
            'plant_late_steps': phase['plant_late_steps'],
            'plant_commands_accepted': phase['plant_commands_accepted'],
            'arming': phase['arming'],
            'skipped': phase['skipped'],
            'pass': phase['pass'],
            'violations': phase['violations'],
        }
    print(json.dumps({
        'model': summary['model'],
        'seed': summary['seed'],
        'phase_s': args.phase_s,
        'inputs': summary['total'],
        'kinds': len(summary['inputs']),
        'inputs_by_kind': summary['inputs'],
        'skipped': summary['skipped'],
        'known_failures_left_out': sorted(summary['known_failures_left_out']),
        'phases': phases,
        'refusals_seen': summary['refusals_seen'],
        'nodes': summary['nodes'],
        'pass': summary['pass'],
        'reasons': summary['reasons'],
        'wall_s': round(wall_s, 1),
    }, indent=2))
    return done.returncode


if __name__ == '__main__':
    raise SystemExit(main())
