"""``couch_chirp``: the paper's identification chirp on the simulated couch, as JSON and a plot.

    couch_chirp --direction {longitudinal,vertical,both} [--amplitude-mm 10] [--f0-hz 0.01]
                [--f1-hz 1.0] [--duration-s 200] --json OUT.json [--plot OUT.png]
                [--params FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
from collections.abc import Sequence

from couch_sim.errors import PlantError
from couch_sim.plant.chirp import DIRECTIONS, Chirp, analyse, plot, run_chirp
from couch_sim.plant.core import PlantParameters

#: What --help says it does, and its example command line.
_SUMMARY = (
    "Runs the identification chirp of Jöhl et al. on the simulated couch (couch_sim's "
    'plant, no ROS) in the given direction and writes the analysis (response phase and '
    'magnitude, base-leg speed and acceleration maxima) as JSON, and a plot. Exit status 0,'
    ' or 2 for invalid arguments or parameters.'
)
_EXAMPLE = 'couch_chirp --direction vertical --duration-s 60 --json chirp.json --plot chirp.png'


def main(argv: Sequence[str] | None = None) -> int:
    """Run the chirp; 0 on success, 2 for invalid arguments or parameters."""
    parser = argparse.ArgumentParser(
        prog='couch_chirp', description=textwrap.fill(_SUMMARY, 88),
        epilog=f'example:\n  {_EXAMPLE}', formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--direction', required=True, choices=DIRECTIONS,
                        help='direction(s) of the table-top motion')
    parser.add_argument('--amplitude-mm', type=float, default=10.0,
                        help='chirp amplitude, 0-50 mm (default: %(default)s)')
    parser.add_argument('--f0-hz', type=float, default=0.01,
                        help='start frequency, Hz (default: %(default)s)')
    parser.add_argument('--f1-hz', type=float, default=1.0,
                        help='end frequency, <= 5 Hz (default: %(default)s)')
    parser.add_argument('--duration-s', type=float, default=200.0,
                        help='chirp duration, 1-3600 s (default: %(default)s)')
    parser.add_argument('--params', help='plant parameter YAML (default: the packaged hexapod)')
    parser.add_argument('--json', required=True, metavar='OUT.json', help='analysis output')
    parser.add_argument('--plot', metavar='OUT.png', help='plot output')
    args = parser.parse_args(argv)
    if not (0.0 < args.amplitude_mm <= 50.0 and 0.0 < args.f0_hz < args.f1_hz <= 5.0
            and 1.0 <= args.duration_s <= 3600.0):
        print('couch_chirp: expected 0 < amplitude <= 50 mm, 0 < f0 < f1 <= 5 Hz, '
              '1 s <= duration <= 3600 s', file=sys.stderr)
        return 2
    try:
        params = PlantParameters.load(args.params)
        chirp = Chirp(args.amplitude_mm * 1e-3, args.f0_hz, args.f1_hz, args.duration_s)
        report = analyse(run_chirp(params, args.direction, chirp))
    except PlantError as err:
        print(f'couch_chirp: {err}', file=sys.stderr)
        return 2
    with open(args.json, 'w') as f:
        json.dump(report, f, indent=1)
    if args.plot:
        plot(report, args.plot)
    print(json.dumps({k: report[k] for k in ('direction', 'base_leg', 'platform',
                                             'real_time_factor')}))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
