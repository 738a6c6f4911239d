#!/usr/bin/env python3
"""Tracking benchmark: the study of ``bench/tracking.yaml`` (the README's tracking table).

Eight settings (predictor or none, tracked directions, imaging latency, imaging rate) on the
six KIM liver traces of ``data/traces/kim/``, with the oracle and the ideal couch as
references, run by the study module (``couch_study``'s, ``couch_sim.evaluation.study``) on
every local core. Prints the study's summary as one JSON object: per setting the per-trace
e_RMS static and tracked (mm), the reductions, their median and the target where one is
set (what ``bench/report_to_md`` reads), the references, the wall time.

    .venv/bin/python bench/bench_tracking.py [--study FILE] [--settings NAME ...]
                                             [--jobs N | --scheduler ADDRESS] [--out DIR]
"""

from __future__ import annotations

import os

from couch_interfaces.environment import set_blas_default

# Before numpy loads, in this process and the workers it starts: one BLAS thread each, as
# in every executable of the suite (couch_interfaces.entry).
set_blas_default(os.environ)

import argparse  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

from couch_sim.errors import SimError  # noqa: E402
from couch_sim.evaluation.study import SerialExecutor, load_study, load_traces, run_study, summarize  # noqa: E402
from couch_sim.evaluation.study_executors import DaskExecutor, LocalExecutor  # noqa: E402
from couch_sim.evaluation.study_report import json_text, write_outputs  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_STUDY = ROOT / 'bench' / 'tracking.yaml'


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--study', type=Path, default=DEFAULT_STUDY)
    parser.add_argument('--settings', nargs='+', help='only these settings of the study')
    where = parser.add_mutually_exclusive_group()
    where.add_argument('--jobs', type=int, help='local processes (default: every core)')
    where.add_argument('--scheduler', help='a Dask scheduler address instead')
    parser.add_argument('--out', type=Path, help='also write the study\'s outputs here')
    args = parser.parse_args()
    try:
        study = load_study(args.study)
        if args.settings:
            study = study.select(args.settings)
        traces = load_traces(study)
        if args.scheduler:
            executor = DaskExecutor(args.scheduler)
        else:
            executor = SerialExecutor() if args.jobs == 1 else LocalExecutor(args.jobs)
        try:
            run = run_study(study, traces, executor)
        finally:
            if isinstance(executor, DaskExecutor):
                executor.close()
    except SimError as err:
        print(f'bench_tracking: {err}', file=sys.stderr)
        return 2
    summary = summarize(run)
    if args.out:
        write_outputs(run, summary, args.out)
    print(json_text(summary))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
