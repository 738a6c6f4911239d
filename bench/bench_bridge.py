#!/usr/bin/env python3
"""Serial bridge benchmark: command round trip and status rate over a real pty.

For each line rate (115 200 baud, and 2 000 000, the highest the mock device is run at in the
tests), starts ``couch_mock_device`` (hexapod, status at 100 Hz) and drives it with
``couch_bridge.driver.CouchDriver`` from this process: ``--commands`` SETPOINT commands one
after another (each to the couch's current position), the round trip measured from writing
the frame to decoding its ACK; and the status frames received per second over the run.
Prints one JSON object.

    .venv/bin/python bench/bench_bridge.py [--commands 1000]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def run(baud: int, commands: int, work: Path) -> dict:
    from couch_bridge.driver import CouchDriver, Outcome
    from couch_bridge.messages import T, joints_payload
    from couch_interfaces.environment import suite_environment
    from couch_interfaces.processes import NodeProcess, find_executable

    link = work / f'tty_{baud}'
    device = NodeProcess('mock', [find_executable('couch_sim', 'couch_mock_device'),
                                  '--port-link', str(link), '--baud', str(baud)],
                         env=suite_environment(), echo=None)
    try:
        assert device.wait_for_line('couch on', 30), device.output()
        driver = CouchDriver(str(link), baud)
        driver.start()
        try:
            assert driver.wait_connected(10), driver.reason
            assert driver.command(T.ENABLE, b'\x01').wait(5) is Outcome.ACK
            time.sleep(0.5)
            s0, t0 = driver.stats.statuses, time.monotonic()
            rtt = []
            for _ in range(commands):
                q = driver.latest.positions.copy()
                cmd = driver.command(T.SETPOINT, joints_payload(q))
                if cmd.wait(2.0) is Outcome.ACK and cmd.answered_at_s is not None \
                        and cmd.sent_at_s is not None:
                    rtt.append(cmd.answered_at_s - cmd.sent_at_s)
            wall = time.monotonic() - t0
            rate = (driver.stats.statuses - s0) / wall
            stats = driver.stats
        finally:
            driver.close()
    finally:
        device.stop()
    ms = np.array(rtt) * 1e3
    return {'baud': baud, 'commands': commands, 'acked': int(ms.size),
            'round_trip_ms': {'p50': float(np.percentile(ms, 50)), 'p99': float(np.percentile(ms, 99)),
                              'max': float(ms.max())},
            'status_rate_hz': rate, 'status_rate_configured_hz': 100,
            'retries': stats.retries, 'bad_frames': stats.bad_frames}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--commands', type=int, default=1000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix='couch-bench-bridge-') as folder:
        report = {'lines': [run(b, args.commands, Path(folder)) for b in (115200, 2_000_000)]}
    print(json.dumps(report, indent=2))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
