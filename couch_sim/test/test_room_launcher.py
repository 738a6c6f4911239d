"""couch_room's supervision of a recorder that stops at a failed write, with stand-in
processes (no ROS): reported with its reason and counts; the room goes on, or with
--stop-on-recorder-failure shuts down as when a node dies."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest

from couch_sim.bags.record_watch import EXIT_WRITE_FAILED, final_line
from couch_sim.room.launcher import NodeSpec, Room, describe_end, room_nodes

LAST_LINE = final_line('/x/bag/metadata.yaml: cannot write it: [Errno 28] No space left on '
                       'device (ENOSPC)', 10, 4, 6, '/x/bag')


def stand_in(spec: NodeSpec, params: Path) -> list[str]:
    """The recorder fails after 0.3 s as couch_record does; any other node runs on."""
    if spec.name == 'couch_record':
        code = (f'import sys, time; time.sleep(0.3); print({LAST_LINE!r}, file=sys.stderr, '
                f'flush=True); sys.exit({EXIT_WRITE_FAILED})')
    else:
        code = 'import time; time.sleep(60)'
    return [sys.executable, '-c', code]


def specs(stop_on_recorder_failure: bool) -> list[NodeSpec]:
    nodes = room_nodes('hexapod', 'plant', Path('unused.yaml'), Path('/tmp'), '/x/bag', None,
                       False, False, stop_on_recorder_failure)
    assert [s.name for s in nodes] == ['couch_record', 'couch_plant']
    return nodes


def test_a_failed_recording_is_reported_and_the_room_goes_on(
        capsys: pytest.CaptureFixture[str]) -> None:
    room = Room(specs(False), Path('unused.yaml'), echo=False, grace_s=0.2, argv=stand_in)
    try:
        room.start()
        assert room.watch(until_s=2.0) == 0  # ran to its end: the recorder did not stop it
        assert room.died is None
        assert room.processes['couch_plant'].returncode is None  # the couch still runs
        assert room.processes['couch_record'].returncode == EXIT_WRITE_FAILED
    finally:
        room.stop()
    why = ('exited with code 3: recording failed: /x/bag/metadata.yaml: cannot write it: '
           '[Errno 28] No space left on device (ENOSPC); 10 messages received, 4 recorded in '
           '/x/bag, 6 lost')
    assert room.failed == {'couch_record': why}
    err = capsys.readouterr().err
    assert err.count(f'couch_room: couch_record {why}; the room goes on without it') == 1, err


def test_with_the_option_a_failed_recording_stops_the_room(
        capsys: pytest.CaptureFixture[str]) -> None:
    room = Room(specs(True), Path('unused.yaml'), echo=False, grace_s=0.2, argv=stand_in)
    started = time.monotonic()
    try:
        room.start()
        assert room.watch(until_s=20.0) == 1
        took_s = time.monotonic() - started
    finally:
        room.stop()
    assert room.died == ('couch_record', EXIT_WRITE_FAILED)
    assert took_s < 10.0  # at the failure (0.3 s) and the grace, not at the deadline
    assert room.processes['couch_plant'].returncode is not None  # stopped with the room
    err = capsys.readouterr().err
    assert ('couch_room: couch_record exited with code 3: recording failed: /x/bag/metadata.yaml'
            in err) and '6 lost; shutting the room down in 0.2 s' in err, err


def test_how_a_node_ended_is_described() -> None:
    assert describe_end(-9, []) == 'killed by signal 9'
    assert describe_end(1, [LAST_LINE]) == 'exited with code 1'  # not a recorder's failure
    assert describe_end(3, ['something else']) == 'exited with code 3'
    assert describe_end(3, ['[couch_record] ' + LAST_LINE]).startswith(
        'exited with code 3: recording failed: /x/bag/metadata.yaml')
