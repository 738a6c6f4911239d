#!/usr/bin/env python3
"""E-stop races, the long form: ``test/adversarial/test_estop_races.py`` with many tries.

Each try fires two to four random calls of the operator's and the drive's services
(``/couch/{estop,reset,stop,enable}``, ``/couch/drive/{estop,reset,stop}``) from several
clients at once at the plant node and the controller, and checks that an e-stop in it is
never lost (controller and drive in ``estop``, a direct setpoint does not move the couch)
and that the controller is in ``estop`` exactly when the drive is. Prints one JSON object:
tries, tries with an e-stop, calls, violations, and how long the controller and the drive
were apart on the e-stop (the longest time per try, as a third process sees them; the
promise is one control tick, 10 ms), with the timeline of each try above 10 ms.

    .venv/bin/python bench/bench_estop_races.py [--tries 1000]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--tries', type=int, default=1000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix='couch-races-') as scratch:
        report = Path(scratch) / 'races.json'
        env = dict(os.environ, COUCH_RACE_TRIES=str(args.tries), COUCH_RACE_REPORT=str(report))
        started = time.monotonic()
        done = subprocess.run(
            [sys.executable, '-m', 'pytest', '-q', '-n0', '--timeout',
             str(max(300, 5 * args.tries)), 'test/adversarial/test_estop_races.py'],
            cwd=ROOT, env=env, capture_output=True, text=True, check=False)
        if not report.exists():
            print(done.stdout[-3000:] + done.stderr[-3000:], file=sys.stderr)
            return 1
        summary = json.loads(report.read_text())
    summary['wall_s'] = round(time.monotonic() - started, 1)
    summary['passed'] = done.returncode == 0
    print(json.dumps(summary, indent=2))
    return 0 if done.returncode == 0 else 1


if __name__ == '__main__':
    raise SystemExit(main())
