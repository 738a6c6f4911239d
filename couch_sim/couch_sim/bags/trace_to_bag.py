"""``couch_trace_to_bag``: a respiratory trace file as a bag of ``/patient/tumor_position``.

    couch_trace_to_bag INPUT --format {kim,extmarker,csv} OUT_BAG [--axes-map X Y Z]
                       [--storage mcap|sqlite3] [--start-time-ns NS]

Each sample becomes a geometry_msgs/PointStamped in ``iec_fixed`` (metres, displacement
from the planned position), stamped and received at ``--start-time-ns`` (default: now) plus
its trace time. ``--axes-map`` names the source column feeding iec x, y, z (``-z`` negates).
A malformed file is refused with the line and the reason (bad number, decimal comma,
terminator row, time not increasing) before anything is written; a failure while writing
removes the partial bag. Exit status 0, or 2 with the reason.
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import textwrap
import time
from collections.abc import Sequence
from pathlib import Path

from couch_interfaces.names import FRAME_ROOM, TOPIC_TUMOR_POSITION
from couch_sim.bags.storage import SplitBagWriter, jazzy_typestore
from couch_sim.bags.traces import DEFAULT_AXES_MAP, FORMATS, Trace, load_trace
from couch_sim.errors import BagError, TraceFormatError

#: What --help says it does, and its example command line.
_SUMMARY = (
    'Converts a respiratory trace file into a bag of /patient/tumor_position: each sample a'
    ' geometry_msgs/PointStamped in iec_fixed (metres, displacement from the planned '
    'position), stamped at --start-time-ns (default: now) plus its trace time. A malformed '
    'file is refused with the line and the reason before anything is written. Exit status '
    '0, or 2 with the reason.'
)
_EXAMPLE = ('couch_trace_to_bag data/traces/kim/LiverTraj_LargeSI70s_robot.txt'
            ' --format kim trace_bag')

POINT = 'geometry_msgs/msg/PointStamped'


def write_trace_bag(trace: Trace, out: str | Path, start_ns: int, storage: str = 'mcap') -> int:
    """Write ``trace`` as a bag; returns the message count. Removes a partial bag on error."""
    out = Path(out)
    store = jazzy_typestore()
    t = store.types
    try:
        with SplitBagWriter(out, storage, split_duration_s=3600.0) as writer:
            writer.add_topic(TOPIC_TUMOR_POSITION, POINT)
            for t_s, p in zip(trace.t_s, trace.position_m):
                ns = start_ns + int(round(float(t_s) * 1e9))
                msg = t[POINT](t['std_msgs/msg/Header'](
                    t['builtin_interfaces/msg/Time'](ns // 1_000_000_000, ns % 1_000_000_000),
                    FRAME_ROOM), t['geometry_msgs/msg/Point'](*(float(v) for v in p)))
                writer.write(TOPIC_TUMOR_POSITION, ns, store.serialize_cdr(msg, POINT))
    except BagError:
        raise
    except Exception:
        shutil.rmtree(out, ignore_errors=True)
        raise
    return int(trace.t_s.size)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog='couch_trace_to_bag', description=textwrap.fill(_SUMMARY, 88),
        epilog=f'example:\n  {_EXAMPLE}', formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('input', help='trace file')
    parser.add_argument('--format', required=True, choices=FORMATS, help='trace file format')
    parser.add_argument('out_bag', help='bag folder to create')
    parser.add_argument('--axes-map', nargs=3, default=list(DEFAULT_AXES_MAP),
                        metavar=('X', 'Y', 'Z'),
                        help='source column feeding iec x, y, z (-z negates)')
    parser.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap')
    parser.add_argument('--start-time-ns', type=int, default=None,
                        help='stamp of the first sample, ns (default: now)')
    parser.add_argument('--duration-s', type=float, default=None,
                        help='keep only the first DURATION_S seconds of the trace (> 0)')
    args = parser.parse_args(argv)
    if args.duration_s is not None and not (math.isfinite(args.duration_s)
                                            and args.duration_s > 0.0):
        parser.error(f'--duration-s must be a finite number > 0, got {args.duration_s}')
    try:
        trace = load_trace(args.input, args.format, args.axes_map)
        if args.duration_s is not None:
            trace = trace.head(args.duration_s)
        if Path(args.out_bag).exists():
            raise BagError(f'{args.out_bag} exists; choose a new folder')
        start = time.time_ns() if args.start_time_ns is None else args.start_time_ns
        count = write_trace_bag(trace, args.out_bag, start, args.storage)
    except (TraceFormatError, BagError) as err:
        print(f'couch_trace_to_bag: {err}', file=sys.stderr)
        return 2
    print(f'{args.out_bag}: {count} messages on {TOPIC_TUMOR_POSITION}, '
          f'{trace.duration_s:.1f} s')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
