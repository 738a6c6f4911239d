#!/usr/bin/env python3
"""Two-host benchmark (issue 32): the room's figures across a link, beside one host's.

Builds two simulated hosts (``couch_sim.room.two_hosts``: network namespaces with their own
``/dev/shm``, a veth between them; root only) and measures, each in its own processes:

- correction request → first setpoint: ``bench/bench_controller.py --external-room`` on the
  console against ``couch_room --host couch`` (PPS plant): the request crosses the link, and
  the setpoint crosses it back to the console where it is timed (an upper bound of the
  one-way figure); beside it the one-host run of ``bench_controller.py`` with the room's
  controller priority (40);
- tracking: a correction and ``--trace-s`` of the demo's liver trace tracked, the operator
  and the tumour source on the console, the reduction from the couch host's bag; the same on
  one host;
- the link cut (``--cuts`` times, a correction at full speed and tracking in turn): the
  controller's stop and the couch at rest after the cut, discovery back
  after the link returns, motion from rest until a new press, the new press taken;
- a rogue on the console (setpoints, reference poses, arms signed with the room key, the
  drive's services): the couch's motion and the drive services it reached.

    sudo .venv/bin/python bench/bench_two_hosts.py [--requests 100] [--trace-s 60] [--cuts 3]
                                                 [--discovery static_peers|server]

Prints JSON.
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

HERE = Path(__file__).resolve().parent


def controller_latency(bed: object | None, requests: int) -> dict[str, object]:
    from couch_interfaces.hosts import CONSOLE, COUCH
    from couch_sim.room.two_host_runs import room

    bench = [sys.executable, str(HERE / 'bench_controller.py'), '--requests', str(requests)]
    if bed is None:
        done = subprocess.run([*bench, '--thread-priority', '40'], capture_output=True,
                              text=True, timeout=600)
        return json.loads(done.stdout)
    couch = bed.start(COUCH, room(COUCH, '--peer', bed.peer_of(COUCH), '--hardware', 'plant',  # type: ignore[attr-defined]
                                  '--model', 'pps', '--no-imaging'))
    try:
        if not couch.wait_for_line('couch_room: running', 30):
            raise RuntimeError(couch.output())
        time.sleep(2.0)
        console = bed.start(CONSOLE, [*bench, '--model', 'pps', '--external-room'])  # type: ignore[attr-defined]
        if console.wait(600) != 0:
            raise RuntimeError(console.output() + couch.output())
        text = console.output()
        return json.loads(text[text.index('{'):])
    finally:
        bed.stop_processes()  # type: ignore[attr-defined]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--requests', type=int, default=100)
    parser.add_argument('--trace-s', type=float, default=60.0)
    parser.add_argument('--cuts', type=int, default=3)
    parser.add_argument('--discovery', default='static_peers', choices=('static_peers', 'server'))
    args = parser.parse_args()

    from couch_interfaces.node_support import isolate_domain
    from couch_sim.room.scenario import TRACE
    from couch_sim.room.two_host_runs import link_cut_run, rogue_run, tracking_run
    from couch_sim.room.two_hosts import TwoHosts, unavailable

    why = unavailable()
    if why is not None:
        print(f'bench_two_hosts: cannot simulate two hosts: {why}', file=sys.stderr)
        return 2
    claim = isolate_domain(lambda text: print(f'bench_two_hosts: {text}', file=sys.stderr))
    os.environ.setdefault('ROS_LOG_DIR', tempfile.mkdtemp(prefix='bench-two-hosts-log-'))
    result: dict[str, object] = {'discovery': args.discovery}
    try:
        with tempfile.TemporaryDirectory(prefix='bench-two-hosts-') as scratch:
            work = Path(scratch)
            with TwoHosts(discovery=args.discovery) as bed:
                result['latency_two_hosts'] = controller_latency(bed, args.requests)
                run = tracking_run(bed, work / 'tracking2', TRACE, args.trace_s)
                result['tracking_two_hosts'] = {k: v for k, v in run.items()
                                                if not isinstance(v, str)}
                cuts = []
                for k in range(args.cuts):
                    during = 'correction' if k % 2 == 0 else 'tracking'
                    cut = link_cut_run(bed, work / f'cut{k}', during, TRACE)
                    cuts.append({k: v for k, v in cut.items() if not isinstance(v, str)})
                result['link_cuts'] = cuts
                rogue = rogue_run(bed, work / 'rogue')
                result['rogue'] = {k: v for k, v in rogue.items() if not isinstance(v, str)}
            result['latency_one_host'] = controller_latency(None, args.requests)
            run = tracking_run(None, work / 'tracking1', TRACE, args.trace_s)
            result['tracking_one_host'] = {k: v for k, v in run.items() if not isinstance(v, str)}
    finally:
        if claim is not None:
            claim.release()
    print(json.dumps(result, indent=2))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
