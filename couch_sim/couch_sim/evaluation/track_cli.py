"""``couch_track``: evaluate tumour tracking on a respiratory trace, offline, without ROS.

    couch_track --trace FILE [--format kim|extmarker|csv|bag] [--latency-s L] [--no-predict]
                [--predictor none|velocity|ridge|pattern|adaptive] [--no-compensate]
                [--directions D [D ...]]
                [--imaging-rate-hz R] [--duration-s S] --json OUT.json [--plot OUT.png]

Closes the loop between the trace (delivered ``--latency-s`` after each sample was true),
the tracking controller with its predictor, and the simulated couch of couch_sim (the
Protura-type hexapod with the paper's limits), faster than real time, and writes
``{"e_rms_static_mm", "e_rms_tracking_mm", "reduction", "latency_s", "predict", ...}``.
Exit status 0, or 2 for an unreadable trace or invalid options.
"""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
from collections.abc import Sequence

from couch_controller.prediction import PREDICTOR_ALIASES, PREDICTORS
from couch_controller.tracking import AXES, DEFAULT_DIRECTIONS, DEFAULT_PREDICTOR, direction_axes
from couch_sim.bags.traces import FORMATS, load_trace, load_trace_bag
from couch_sim.errors import EvaluationError, SimError
from couch_sim.evaluation.evaluate import TrackingResult, evaluate
from couch_sim.plant.core import PlantParameters, default_parameters

#: What --help says it does, and its example command line.
_SUMMARY = (
    'Evaluates tumour tracking on a respiratory trace offline, without ROS: the trace '
    '(delivered --latency-s after each sample was true), the tracking controller with its '
    'predictor and the simulated Protura-type hexapod, faster than real time. Writes the '
    'e_RMS without and with tracking and the reduction as JSON (and a plot). Exit status 0,'
    ' or 2 for an unreadable trace or invalid options.'
)
_EXAMPLE = ('couch_track --trace data/traces/kim/LiverTraj_LargeSI70s_robot.txt'
            ' --latency-s 0.2 --directions lateral longitudinal vertical --json out.json'
            ' --plot out.png')



def plot(result: TrackingResult, path: str) -> None:
    """Tumour displacement, couch displacement and tracking error per axis, to a PNG."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(9, 7))
    for k, (ax, name) in enumerate(zip(axes, AXES)):
        ax.plot(result.t_s, result.tumour_m[:, k] * 1e3, label='tumour (static error)', lw=0.8)
        ax.plot(result.t_s, -result.couch_m[:, k] * 1e3, label='couch (negated)', lw=0.8)
        ax.plot(result.t_s, result.error_m[:, k] * 1e3, label='tracking error', lw=0.8)
        ax.set_ylabel(f'{name} (mm)')
        ax.grid(True, linewidth=0.3)
    axes[0].legend(loc='upper right', fontsize=8)
    axes[-1].set_xlabel('time (s)')
    mode = f'{result.predictor}' if result.predict else 'no prediction'
    axes[0].set_title(f'{result.trace}: e_RMS {result.e_rms_static_mm:.2f} → '
                      f'{result.e_rms_tracking_mm:.2f} mm ({100 * result.reduction:.0f} %), '
                      f'latency {result.latency_s:g} s, {mode}')
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog='couch_track', description=textwrap.fill(_SUMMARY, 88),
        epilog=f'example:\n  {_EXAMPLE}', formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--trace', required=True, help='trace file or bag directory')
    parser.add_argument('--format', choices=(*FORMATS, 'bag'), default='kim')
    parser.add_argument('--latency-s', type=float, default=0.0,
                        help='imaging latency: each sample arrives this long after it was true')
    parser.add_argument('--no-predict', action='store_true',
                        help='command the newest measured position (no forecast)')
    parser.add_argument('--predictor', choices=[*PREDICTORS, *PREDICTOR_ALIASES],
                        default=DEFAULT_PREDICTOR,
                        help='forecast of the tumour position (none: the newest measured '
                        'position; hold is an alias of none; default: %(default)s)')
    parser.add_argument('--no-compensate', action='store_true',
                        help='do not invert the couch\'s identified response (the forecast '
                        'then covers the couch\'s lag too)')
    parser.add_argument('--directions', nargs='+', default=list(DEFAULT_DIRECTIONS),
                        choices=list(AXES), help='tracked directions (default: the paper\'s)')
    parser.add_argument('--imaging-rate-hz', type=float,
                        help='sample the trace at this rate instead of its own samples (a rate '
                        'of 100 with --latency-s 0 stands for a position known at once)')
    parser.add_argument('--duration-s', type=float, help='use only the first S seconds')
    parser.add_argument('--params', help='plant parameter file (default: the packaged hexapod)')
    parser.add_argument('--json', required=True, help='output JSON file')
    parser.add_argument('--plot', help='output PNG file')
    args = parser.parse_args(argv)
    try:
        direction_axes(args.directions)
        if not args.latency_s >= 0.0:
            raise EvaluationError(f'--latency-s must be >= 0, got {args.latency_s}')
        trace = (load_trace_bag(args.trace) if args.format == 'bag'
                 else load_trace(args.trace, args.format))
        if args.duration_s is not None:
            trace = trace.head(args.duration_s)
        params = PlantParameters.load(args.params) if args.params else default_parameters('hexapod')
        result = evaluate(trace, params, latency_s=args.latency_s, predict=not args.no_predict,
                          directions=tuple(args.directions), predictor=args.predictor,
                          imaging_rate_hz=args.imaging_rate_hz,
                          compensate=not args.no_compensate)
    except (SimError, ValueError) as err:  # ValueError: the controller's direction check
        print(f'couch_track: {err}', file=sys.stderr)
        return 2
    summary = result.summary()
    with open(args.json, 'w') as f:
        json.dump(summary, f, indent=2)
    if args.plot:
        plot(result, args.plot)
    print(json.dumps({k: summary[k] for k in ('trace', 'e_rms_static_mm', 'e_rms_tracking_mm',
                                              'reduction', 'latency_s', 'predict')}))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
