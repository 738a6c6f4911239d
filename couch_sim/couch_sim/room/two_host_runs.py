"""The runs of a room on two hosts that the tests assert on and ``bench/bench_two_hosts.py``
reports: tracking across the link (or on one host, for the comparison), the link cut at full
speed, and a rogue on the console. Each returns its figures as a dict; each starts its
processes on the bed (``TwoHosts.start``) and stops them before it returns.

The couch host runs ``couch_room --host couch --hardware plant --record BAG``; the figures
come from that bag (the couch's joint states, the controller's statuses, the console's
topics as the couch host received them). All hosts of a bed share the machine's clock.
"""

from __future__ import annotations

import math
import re
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from couch_interfaces import names
from couch_interfaces.hosts import CONSOLE, COUCH
from couch_interfaces.processes import NodeProcess, find_executable
from couch_sim.bags.report import summarize
from couch_sim.bags.trace_to_bag import write_trace_bag
from couch_sim.bags.traces import load_trace
from couch_sim.room.two_hosts import TwoHosts

#: Faster than this, a joint moves (m/s): far above the plant's noise at rest.
MOVING_M_S = 1e-4
#: Slower than this, a joint has all but stopped (5 % of the hexapod's 20 mm/s).
SLOW_M_S = 1e-3


def tool(*args: str) -> list[str]:
    """A tool of ``couch_sim.room.host_tools`` (a counter, a publisher, the operator, a
    rogue)."""
    return [sys.executable, '-m', 'couch_sim.room.host_tools', *args]


def room(host: str | None, *args: str) -> list[str]:
    """``couch_room`` for ``host`` (None: the whole room on one host)."""
    where = [] if host is None else ['--host', host]
    return [find_executable('couch_sim', 'couch_room'), *where, *args]


def wait_for(condition: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > end:
            return False
        time.sleep(0.05)
    return True


def joint_positions(bag: Path) -> tuple[np.ndarray, np.ndarray]:
    """(stamps s, positions) of the couch's joint states in ``bag``."""
    _, data, _ = summarize(bag)
    msgs = [m for _, m in data[names.TOPIC_JOINT_STATES]]
    stamps = np.array([m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in msgs])
    return stamps, np.array([list(m.position) for m in msgs])


def commands_between(bag: Path, start_s: float, end_s: float) -> int:
    """How many setpoints and reference poses the controller sent the drive, stamped from
    ``start_s`` to ``end_s`` (s since the epoch), by ``bag``."""
    _, data, _ = summarize(bag)
    count = 0
    for topic in (names.TOPIC_SETPOINT, names.TOPIC_REFERENCE_POSE):
        for _, msg in data.get(topic, []):
            stamp_s = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            count += start_s <= stamp_s <= end_s
    return count


def _logged_s(process: NodeProcess, text: str) -> float | None:
    """The ROS log time (s since the epoch) of the first line of ``process`` with ``text``."""
    for line in list(process.lines):
        found = re.search(r'\[(\d+\.\d+)\]', line)
        if text in line and found:
            return float(found.group(1))
    return None


def start_couch(bed: TwoHosts, bag: Path, *args: str) -> NodeProcess:
    """The couch host's half, recording to ``bag``, once it runs."""
    couch = bed.start(COUCH, room(COUCH, '--peer', bed.peer_of(COUCH), '--hardware', 'plant',
                                  '--record', str(bag), *args))
    if not couch.wait_for_line('couch_room: running', 30):
        raise RuntimeError('the couch half did not start:\n' + couch.output())
    return couch


class _Local:
    """The bed's ``start`` on this host alone (one-host runs)."""

    def __init__(self) -> None:
        self.processes: list[NodeProcess] = []

    def start(self, host: str, argv: Sequence[str], name: str | None = None) -> NodeProcess:
        process = NodeProcess(name or Path(argv[0]).name, list(argv), echo=None)
        self.processes.append(process)
        return process

    def stop(self) -> None:
        for process in reversed(self.processes):
            process.stop()


def tracking_run(bed: TwoHosts | None, work: Path, trace_file: Path,
                 trace_s: float = 60.0) -> dict[str, Any]:
    """A correction (4, −12, 6 mm) then ``trace_s`` of the liver trace tracked, the operator
    and the tumour source on the console, the rest on the couch host (``bed`` None: all on
    this host, LOCALHOST). Returns the tracking reduction and what the couch host recorded."""
    work.mkdir(parents=True, exist_ok=True)
    trace = load_trace(trace_file, 'kim').head(trace_s)
    trace_bag, bag = work / 'trace', work / 'room'
    write_trace_bag(trace, trace_bag, time.time_ns())
    local = _Local()
    hosts: Any = bed if bed is not None else local
    try:
        if bed is not None:
            couch = start_couch(bed, bag)
        else:
            couch = local.start(COUCH, room(None, '--hardware', 'plant', '--no-imaging',
                                             '--record', str(bag)))
            if not couch.wait_for_line('couch_room: running', 30):
                raise RuntimeError('the room did not start:\n' + couch.output())
        # A person at the pendant: a lapse (the machine busy) is released and pressed again.
        # The request once the recorder subscribes too (it records it then).
        operator = hosts.start(CONSOLE, tool('operator', str(trace_s + 25), '--press-again',
                                             '--subscribers', '2',
                                             '--correction-mm', '4', '-12', '6'))
        if not couch.wait_for_line('correction settled', 40):
            raise RuntimeError('the correction did not settle:\n' + operator.output()
                               + couch.output())
        replay = hosts.start(CONSOLE, [find_executable('couch_sim', 'couch_replay'), '--ros-args',
                                       '-p', f'bag:={trace_bag}', '-p', 'restamp:=true'])
        if replay.wait(trace_s + 60) != 0:
            raise RuntimeError('the replay failed:\n' + replay.output())
        time.sleep(0.5)
        operator.stop()
        couch.stop()
    finally:
        local.stop()
        if bed is not None:
            bed.stop_processes()
    summary, _, _ = summarize(bag)
    return {'reduction': summary['tracking']['reduction'],
            'e_rms_static_mm': summary['tracking']['e_rms_static_mm'],
            'e_rms_tracking_mm': summary['tracking']['e_rms_tracking_mm'],
            'trace_samples': int(trace.t_s.size),
            'tumour_positions_recorded': summary['topics'].get(
                names.TOPIC_TUMOR_POSITION, {}).get('count', 0),
            'requests_recorded': summary['topics'].get(
                names.TOPIC_CORRECTION_REQUEST, {}).get('count', 0),
            'operator': operator.output(), 'couch': couch.output()}


def link_cut_run(bed: TwoHosts, work: Path, during: str = 'correction',
                 trace_file: Path | None = None, cut_after_s: float = 1.0,
                 down_s: float = 4.0, watch_s: float = 3.0) -> dict[str, Any]:
    """The link cut ``cut_after_s`` into a motion and restored ``down_s`` later, the
    operator's pendant refreshing all along. ``during``: ``correction``, a 60 mm sideways
    correction (the legs at full speed); ``tracking``, the liver trace ``trace_file`` replayed
    on the console and tracked (its tumour positions go on arriving after the link returns).
    Returns when the controller stopped and the couch was at rest after the cut, when the
    refreshes were heard (and refused) again after the link returned, the motion from then
    until ``watch_s`` later, and whether a new press (release, press) enabled motion again."""
    if during not in ('correction', 'tracking'):
        raise ValueError(f'during must be correction or tracking, got {during!r}')
    work.mkdir(parents=True, exist_ok=True)
    bag = work / 'room'
    couch = start_couch(bed, bag)
    correction = ('--correction-mm', '0', '60', '0') if during == 'correction' else ()
    operator = bed.start(CONSOLE, tool('operator', '60', *correction))
    try:
        if during == 'tracking':
            if trace_file is None:
                raise ValueError('tracking needs a trace_file')
            trace_bag = work / 'trace'
            write_trace_bag(load_trace(trace_file, 'kim').head(40.0), trace_bag, time.time_ns())
            bed.start(CONSOLE, [find_executable('couch_sim', 'couch_replay'), '--ros-args',
                                '-p', f'bag:={trace_bag}', '-p', 'restamp:=true'])
        started = 'correction started' if during == 'correction' else 'tracking started'
        if not couch.wait_for_line(started, 30):
            raise RuntimeError(f'no {during}:\n' + operator.output() + couch.output())
        time.sleep(cut_after_s)
        cut_s = time.time()
        bed.cut()
        stopped = couch.wait_for_line('enable not refreshed', 5)
        stop_s = _logged_s(couch, 'enable not refreshed') or math.inf
        time.sleep(max(down_s - (time.time() - cut_s), 0.0))
        restored_s = time.time()
        bed.restore()
        heard = wait_for(lambda: 'lapsed' in operator.output(), 10)
        back_s = time.time()
        time.sleep(watch_s)
        still_s = time.time()
        operator.stop()
        again = bed.start(CONSOLE, tool('operator', '3', '--release-first'), name='new press')
        again.wait(60)
        couch.stop()
    finally:
        bed.stop_processes()
    stamps, positions = joint_positions(bag)
    commands = commands_between(bag, restored_s, still_s)
    speed = np.abs(np.diff(positions, axis=0)).max(axis=1) / np.maximum(np.diff(stamps), 1e-6)
    moving = stamps[1:][speed > MOVING_M_S]
    before = moving[moving < cut_s]
    during_cut = moving[moving < restored_s]
    last_motion = float(during_cut.max()) if during_cut.size else cut_s
    fast = stamps[1:][(speed > SLOW_M_S) & (stamps[1:] < restored_s)]
    last_fast = float(fast.max()) if fast.size else cut_s
    # From the link's return until the new press: the pendant's refreshes, refused.
    rest = positions[(stamps > restored_s) & (stamps < still_s)]
    return {'during': during,
            'moved_before_cut': bool(before.size),
            'stop_reported': stopped,
            'stop_after_cut_s': stop_s - cut_s,
            'at_rest_after_cut_s': last_motion - cut_s,
            'under_1_mm_s_after_cut_s': last_fast - cut_s,
            'refreshes_heard_again': heard,
            'discovery_back_s': back_s - restored_s,
            'moved_after_rest_um': float(np.abs(rest - rest[0]).max() * 1e6) if rest.size else 0.0,
            'commands_after_return': commands,
            'commands_before_cut': commands_between(bag, 0.0, cut_s),
            'new_press_enabled': 'enable ok' in again.output(),
            'operator': operator.output(), 'couch': couch.output(), 'again': again.output()}


def rogue_run(bed: TwoHosts, work: Path, seconds: float = 6.0) -> dict[str, Any]:
    """A rogue on the console for ``seconds`` (setpoints, reference poses, arms signed with
    the room key, the drive's services), then the operator pressing the enable. Returns the
    couch's motion, the drive services the rogue reached, and whether the operator was
    heard."""
    work.mkdir(parents=True, exist_ok=True)
    bag = work / 'room'
    couch = start_couch(bed, bag)
    try:
        time.sleep(2.0)
        rogue = bed.start(CONSOLE, tool('rogue', str(seconds)))
        rogue.wait(seconds + 30)
        operator = bed.start(CONSOLE, tool('operator', '2'))
        operator.wait(60)
        couch.stop()
    finally:
        bed.stop_processes()
    _, positions = joint_positions(bag)
    said = rogue.output()
    return {'moved_um': float(np.abs(positions - positions[0]).max() * 1e6),
            'joint_states': len(positions),
            'reached': [line.split()[1] for line in said.splitlines() if line.startswith('reached ')],
            'unreachable': [line.split()[1] for line in said.splitlines()
                            if line.startswith('unreachable ')],
            'room_key_read': 'room key read' in said,
            'operator_heard': 'enable ok' in operator.output(),
            'rogue': said, 'operator': operator.output(), 'couch': couch.output()}
