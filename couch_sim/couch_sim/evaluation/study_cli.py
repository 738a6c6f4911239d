"""``couch_study``: a grid of tracking settings over folders of traces, offline, without ROS.

    couch_study STUDY.yaml --out DIR [--jobs N | --scheduler ADDRESS] [--cross-validate]
                [--traces-limit N] [--duration-s S] [--check-targets] [--quiet]

Runs every setting of the study file (``couch_sim.evaluation.study``) and its references
(the oracle, the ideal couch) on every trace, on all local cores or on a Dask cluster, and
writes rows.csv, rows.json, summary.json, summary.md and summary.png into DIR. Exit status
0; 2 for a bad study file, trace or option; 1 when the run fails, or with --check-targets
when a target is not met.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from collections.abc import Sequence
from pathlib import Path

from couch_sim.errors import SimError, StudyError
from couch_sim.evaluation.study import (
    Executor,
    SerialExecutor,
    Task,
    load_study,
    load_traces,
    run_study,
    summarize,
)
from couch_sim.evaluation.study_executors import DaskExecutor, LocalExecutor, local_cores
from couch_sim.evaluation.study_report import write_outputs

_SUMMARY = (
    'Runs a study offline, without ROS: every tracking setting of the study file (YAML: '
    'traces, settings with grids, references, targets, cross-validation) on every trace, '
    'with the oracle (the true future position as the forecast) and the ideal couch (only '
    'the speed and acceleration limits, no lag) as references, on all local cores or on a '
    'Dask cluster. Writes rows.csv and rows.json (one row per trace and setting), '
    'summary.json, summary.md and summary.png into --out. Exit status 0; 2 for a bad study '
    'file, trace or option; 1 when the run fails, or with --check-targets when a target is '
    'not met.'
)
_EXAMPLE = 'couch_study bench/tracking.yaml --out out/study --duration-s 60'


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'expected a whole number >= 1, got {text!r}') from None
    if value < 1:
        raise argparse.ArgumentTypeError(f'expected a whole number >= 1, got {text!r}')
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'expected seconds > 0, got {text!r}') from None
    if not value > 0.0 or value == float('inf'):
        raise argparse.ArgumentTypeError(f'expected seconds > 0, got {text!r}')
    return value


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog='couch_study', description=textwrap.fill(_SUMMARY, 88),
        epilog=f'example:\n  {_EXAMPLE}\n  couch_study bench/tracking.yaml --out out/study '
               '--scheduler tcp://host:8786',
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('study', type=Path, help='the study file (YAML)')
    p.add_argument('--out', type=Path, required=True, help='output folder (created if missing)')
    where = p.add_mutually_exclusive_group()
    where.add_argument('--jobs', type=_positive_int,
                       help=f'local worker processes (default: every core, {local_cores()} here;'
                       ' 1 runs in this process)')
    where.add_argument('--scheduler', metavar='ADDRESS',
                       help='run on the Dask distributed cluster of this scheduler '
                       '(tcp://host:8786); its workers need this package installed')
    p.add_argument('--cross-validate', action='store_true',
                   help='cross-validate every setting with a grid over hyper-parameters (keys '
                   'other than latency_s), leave one trace out, unless the study names its '
                   'families under cross_validation:')
    p.add_argument('--traces-limit', type=_positive_int, metavar='N',
                   help='only the first N traces of the study (for a quick run)')
    p.add_argument('--duration-s', type=_positive_float, metavar='S',
                   help='only the first S seconds of each trace (for a quick run)')
    p.add_argument('--check-targets', action='store_true',
                   help='exit 1 when a setting misses its target')
    p.add_argument('--quiet', action='store_true', help='no progress bar and no summary')
    return p


def _executor(args: argparse.Namespace) -> Executor:
    if args.scheduler:
        return DaskExecutor(args.scheduler)
    jobs = args.jobs or local_cores()
    return SerialExecutor() if jobs == 1 else LocalExecutor(jobs)


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        study = load_study(args.study)
        if args.cross_validate and not study.families:
            families = study.default_families()
            if not families:
                raise StudyError(f'{args.study}: --cross-validate: no setting has a grid over '
                                 'hyper-parameters (a key other than latency_s)')
            study = study.with_families(families)
        traces = load_traces(study, args.traces_limit, args.duration_s)
        if study.families and len(traces) < 2:
            raise StudyError(f'{args.study}: cross-validation leaves one trace out and needs '
                             f'at least two traces, got {len(traces)}')
        executor = _executor(args)
    except SimError as err:
        print(f'couch_study: {err}', file=sys.stderr)
        return 2
    from tqdm import tqdm

    try:
        total = len(traces) * (len(study.settings) + len(study.reference_names()))
        with tqdm(total=total, unit='row', file=sys.stderr, desc='couch_study',
                  disable=args.quiet or not sys.stderr.isatty()) as bar:
            def done(task: Task) -> None:
                bar.update(task.rows)
                bar.set_postfix_str(task.trace.name[:30], refresh=False)

            run = run_study(study, traces, executor, on_done=done)
        summary = summarize(run)
        paths = write_outputs(run, summary, args.out)
    except (SimError, OSError) as err:
        print(f'couch_study: {err}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print('couch_study: interrupted', file=sys.stderr)
        return 130
    finally:
        close = getattr(executor, 'close', None)
        if close is not None:
            close()
    if not args.quiet:
        print(_report(summary, paths))
    missed = [name for name, s in summary['settings'].items() if s['met'] is False]
    if args.check_targets and missed:
        print(f'couch_study: target not met: {", ".join(missed)}', file=sys.stderr)
        return 1
    return 0


def _report(summary: dict, paths: Sequence[Path]) -> str:
    lines = [f'couch_study: {len(summary["traces"])} traces, {summary["rows"]} rows in '
             f'{summary["wall_s"]:.1f} s ({summary["executor"]})']
    width = max(len(n) for n in [*summary['settings'], *summary['references']])
    for name, entry in summary['settings'].items():
        target = '' if entry['target'] is None else \
            f'  target {100 * entry["target"]:.0f} %: {"met" if entry["met"] else "NOT MET"}'
        oracle = entry['median_fraction_of_oracle']
        share = '' if oracle is None else f'  ({100 * oracle:.0f} % of the oracle)'
        lines.append(f'  {name:<{width}}  median {100 * entry["median_reduction"]:5.1f} %'
                     f'{share}{target}')
    for name, entry in summary['references'].items():
        lines.append(f'  {name:<{width}}  median {100 * entry["median_reduction"]:5.1f} %')
    for base, report in (summary.get('cross_validation') or {}).items():
        for group in report['groups']:
            loto = ', '.join(f'{c}: {100 * v:.1f} %' for c, v in group['loto_median'].items())
            lines.append(f'  cross-validation {base}: chosen on all {group["chosen_on_all"]}; '
                         f'leave-one-trace-out median {loto}')
    lines.append(f'  outputs: {", ".join(str(p) for p in paths)}')
    return '\n'.join(lines)


if __name__ == '__main__':
    raise SystemExit(main())
