"""Issue 32: a room on two hosts, the console and the couch, joined by one link.

Each test builds two simulated hosts (``couch_sim.room.two_hosts``: network namespaces, each
with its own ``/dev/shm`` and host name, joined by a veth), starts a half of the room on
each (``couch_room --host``), and cuts and restores the link. Skipped, with the reason,
where network namespaces are not available (not root); on this project's machines and in
CI they run.
"""

from __future__ import annotations

import re
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from couch_interfaces import names
from couch_interfaces.hosts import CONSOLE, COUCH, RoomHosts
from couch_interfaces.processes import NodeProcess, find_executable
from couch_sim.bags.report import summarize
from couch_sim.bags.trace_to_bag import write_trace_bag
from couch_sim.bags.traces import load_trace
from couch_sim.room.scenario import TRACE
from couch_sim.room.two_hosts import TwoHosts, unavailable

pytestmark = pytest.mark.skipif(unavailable() is not None,
                                reason=f'two simulated hosts: {unavailable()}')

Start = Callable[..., NodeProcess]


@pytest.fixture
def hosts() -> Iterator[tuple[TwoHosts, Start]]:
    """Two hosts and ``start(host, argv, name=...)``, which runs ``argv`` on ``host`` with
    the environment of a two-host room there; every process is stopped, then the hosts
    removed."""
    bed = TwoHosts().up()
    started: list[NodeProcess] = []

    def start(host: str, argv: list[str], name: str | None = None) -> NodeProcess:
        executable = Path(argv[0]).name
        env = RoomHosts(host, bed.peer_of(host)).environment(executable)
        process = NodeProcess(name or f'{host}:{executable}', bed.command(host, argv),
                              env=env, echo=None)
        started.append(process)
        return process

    try:
        yield bed, start
    finally:
        for process in reversed(started):
            process.stop()
        bed.down()


def tool(*args: str) -> list[str]:
    """A tool of ``couch_sim.room.host_tools`` (a counter, a publisher, the operator, a
    rogue)."""
    return [sys.executable, '-m', 'couch_sim.room.host_tools', *args]


def room(host: str, *args: str) -> list[str]:
    return [find_executable('couch_sim', 'couch_room'), '--host', host, *args]


def last_count(process: NodeProcess) -> int:
    counts = [int(line.split()[1]) for line in list(process.lines) if line.startswith('count ')]
    return counts[-1] if counts else -1


def wait_for(condition: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > end:
            return False
        time.sleep(0.05)
    return True


def test_nothing_crosses_but_the_link(hosts: tuple[TwoHosts, Start], tmp_path: Path) -> None:
    """The bed's isolation: the hosts have their own /dev/shm and host names; with the link
    up a publisher on the console reaches a subscriber on the couch; with it down nothing
    at all arrives (not the running pair's messages, not a pair started while it is down:
    no shared memory, no loopback between the hosts); up again, the running pair finds
    itself again within 5 s."""
    bed, start = hosts
    marker = f'couch-bed-{time.monotonic_ns()}'
    assert start(CONSOLE, ['sh', '-c', f'touch /dev/shm/{marker} && hostname']).wait(10) == 0
    couch_side = start(COUCH, ['sh', '-c', f'ls /dev/shm/{marker}; hostname'])
    couch_side.wait(10)
    assert 'No such file' in couch_side.output() and 'couch' in couch_side.output(), \
        couch_side.output()

    topic = '/couch/bed_test'
    start(CONSOLE, tool('publish', topic, '60'))
    counter = start(COUCH, tool('count', topic, '60'))
    assert wait_for(lambda: last_count(counter) > 20, 20), counter.output()
    bed.cut()
    time.sleep(0.3)  # what was in flight
    at_cut = last_count(counter)
    late = start(COUCH, tool('count', topic, '3'), name='late counter')
    start(CONSOLE, tool('publish', topic, '3'), name='late publisher')
    time.sleep(3.0)
    assert last_count(counter) == at_cut, 'messages crossed a cut link'
    assert late.wait(10) == 0 and last_count(late) == 0, late.output()
    restored = time.monotonic()
    bed.restore()
    assert wait_for(lambda: last_count(counter) > at_cut, 5.0), 'not back within 5 s'
    print(f'back after {time.monotonic() - restored:.2f} s')


@pytest.mark.long
def test_a_correction_and_a_minute_of_tracking_across_the_link(
        hosts: tuple[TwoHosts, Start], tmp_path: Path) -> None:
    """The couch host runs the plant, the controller, the relay and the recorder; the
    console the replayed liver trace (the tumour source) and the operator, who requests a
    correction and holds the enable for a minute of tracking. The correction settles, the
    tracking reduces the tumour's motion relative to the beam as on one host, and the couch
    host's recorder records the console's topics too (the requests and tumour positions)."""
    bed, start = hosts
    trace_bag = tmp_path / 'trace'
    trace = load_trace(TRACE, 'kim').head(60.0)
    write_trace_bag(trace, trace_bag, time.time_ns())
    bag = tmp_path / 'room'
    couch = start(COUCH, room(COUCH, '--peer', bed.peer_of(COUCH), '--hardware', 'plant',
                              '--record', str(bag)))
    assert couch.wait_for_line('couch_room: running', 30), couch.output()
    operator = start(CONSOLE, tool('operator', '80', '--correction-mm', '4', '-12', '6'))
    assert wait_for(lambda: 'correction requested' in operator.output(), 30), (
        operator.output() + couch.output())
    assert couch.wait_for_line('correction settled', 30), couch.output()
    console = start(CONSOLE, room(CONSOLE, '--peer', bed.peer_of(CONSOLE), '--no-imaging',
                                  '--replay', str(trace_bag)))
    assert console.wait_for_line('couch_replay', 30), console.output()
    assert wait_for(lambda: console.returncode is not None or any(
        'replay done' in line or 'finished' in line for line in console.lines), 120), \
        console.output()
    console.stop()
    couch.stop()
    summary, data, _ = summarize(bag)
    tracking = summary['tracking']
    print(f'tracking reduction across the link {100 * tracking["reduction"]:.1f} %')
    assert tracking['reduction'] > 0.6, (tracking, couch.output()[-3000:])
    topics = summary['topics']
    assert topics[names.TOPIC_CORRECTION_REQUEST]['count'] >= 1, topics
    # Every tumour position of the trace crossed the link and was recorded, but those sent
    # before the couch host's nodes had found the replay (discovery: well under a second).
    assert topics[names.TOPIC_TUMOR_POSITION]['count'] >= len(trace.t_s) - 10, topics
    assert 'ok' in operator.output() and 'refused' not in operator.output(), operator.output()


def joint_positions(bag: Path) -> tuple[np.ndarray, np.ndarray]:
    """(stamps s, positions) of the couch's joint states in ``bag``."""
    _, data, _ = summarize(bag)
    msgs = [m for _, m in data[names.TOPIC_JOINT_STATES]]
    stamps = np.array([m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in msgs])
    return stamps, np.array([list(m.position) for m in msgs])


def test_a_cut_link_stops_the_couch_and_it_does_not_move_again_until_a_new_press(
        hosts: tuple[TwoHosts, Start], tmp_path: Path) -> None:
    """A long correction (60 mm sideways, at the legs' full speed) and the link cut 1 s into
    it. The enable held across the link expires within its 0.5 s and the couch brakes to
    rest within 1.0 s of the cut; the operator's pendant goes on refreshing. The link back,
    the refreshes reach the controller again (discovery back within 5 s) and are refused
    (the enable lapsed): 0 µm of motion until the operator releases and presses again."""
    bed, start = hosts
    bag = tmp_path / 'room'
    couch = start(COUCH, room(COUCH, '--peer', bed.peer_of(COUCH), '--hardware', 'plant',
                              '--record', str(bag)))
    assert couch.wait_for_line('couch_room: running', 30), couch.output()
    operator = start(CONSOLE, tool('operator', '60', '--correction-mm', '0', '60', '0'))
    assert couch.wait_for_line('correction started', 30), operator.output() + couch.output()
    time.sleep(1.0)
    cut_s = time.time()
    bed.cut()
    assert couch.wait_for_line('enable not refreshed', 5), couch.output()
    time.sleep(3.0)
    restored_s = time.time()
    bed.restore()
    assert wait_for(lambda: 'lapsed' in operator.output(), 10), operator.output()
    back_s = time.time()
    time.sleep(3.0)  # the pendant refreshing, refused
    still_s = time.time()
    operator.stop()
    again = start(CONSOLE, tool('operator', '3', '--release-first'), name='new press')
    assert again.wait(20) == 0 and 'enable ok' in again.output(), again.output()
    couch.stop()
    stamps, positions = joint_positions(bag)
    speed = np.abs(np.diff(positions, axis=0)).max(axis=1) / np.maximum(np.diff(stamps), 1e-6)
    moving = stamps[1:][speed > 1e-4]  # faster than 0.1 mm/s
    assert moving.size and moving[0] < cut_s, 'the couch did not move before the cut'
    last_motion = moving[moving < restored_s].max()
    assert last_motion - cut_s <= 1.0, f'at rest {last_motion - cut_s:.2f} s after the cut'
    rest = positions[(stamps > last_motion) & (stamps < still_s)]
    assert np.abs(rest - rest[0]).max() == pytest.approx(0.0, abs=1e-6), \
        'moved after the link returned'
    assert back_s - restored_s < 5.0, f'discovery back after {back_s - restored_s:.1f} s'


def test_a_rogue_on_the_console_moves_nothing_and_reaches_no_drive_service(
        hosts: tuple[TwoHosts, Start], tmp_path: Path) -> None:
    """A rogue on the console host, with the room key even, publishes setpoints, reference
    poses and arms naming every drive, and calls the drive's services: the drive, bound to
    the couch host's loopback, receives none of it (0 µm, every drive service unreachable),
    while the controller, the couch host's door, answers the console as on one host. (It
    sees the rogue's arms, as it watches for a second commander: while they come it
    refuses to enable, and says why.)"""
    bed, start = hosts
    bag = tmp_path / 'room'
    couch = start(COUCH, room(COUCH, '--peer', bed.peer_of(COUCH), '--hardware', 'plant',
                              '--record', str(bag)))
    assert couch.wait_for_line('couch_room: running', 30), couch.output()
    time.sleep(2.0)
    rogue = start(CONSOLE, tool('rogue', '6'))
    assert rogue.wait(30) == 0, rogue.output()
    said = rogue.output()
    assert 'room key read' in said, said
    for service in (names.SERVICE_DRIVE_RESET, names.SERVICE_DRIVE_STOP, names.SERVICE_DRIVE_ESTOP):
        assert f'unreachable {service}' in said, said
    # The door answers: the console's operator is heard.
    operator = start(CONSOLE, tool('operator', '2'))
    assert operator.wait(20) == 0 and 'enable ok' in operator.output(), operator.output()
    couch.stop()
    _, positions = joint_positions(bag)
    assert len(positions) > 300
    assert np.abs(positions - positions[0]).max() <= 1e-6, 'the couch moved'
    drive_said = [line for line in couch.lines if line.startswith('[couch_plant]')]
    assert not any('rogue' in line for line in drive_said), drive_said
    # The controller sees the rogue's arms (it is on the network, and watches for another
    # commander): it refuses to enable while they come, and says so; then the room goes on.
    assert re.search(r'armed by another controller \(/couch_host_rogue', couch.output())
