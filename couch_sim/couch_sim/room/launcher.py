"""``couch_room``: start the treatment room, one process per node, and supervise it.

    couch_room [--params room.yaml] [--model hexapod] [--hardware plant|bridge]
               [--record BAG [--stop-on-recorder-failure]] [--replay BAG] [--no-imaging]
               [--no-controller] [--for-s S]
               [--host console|couch --peer ADDRESS [--discovery static_peers|server]]

There is no ``ros2 launch`` in the PyPI wheels: this starts each node of the suite as its
own process with ``--ros-args --params-file FILE`` (a ROS 2 parameter file: one section per
node name, ``ros__parameters`` under it) plus the chosen model, and supervises them: every
line of their output prefixed with the node's name, a clear message and an orderly shutdown
of everything when a node dies, SIGINT and SIGTERM handled, no orphans (each child leads its
own process group and is stopped with SIGTERM, then SIGKILL). ``--hardware plant`` runs
``couch_plant``; ``--hardware bridge`` runs ``couch_mock_device`` behind a pty and
``couch_bridge``. ``couch_sim/room/launch/room.launch.py`` mirrors it for a full Jazzy install.
The packaged parameter file is ``couch_sim/room/config/room.yaml``.

A recorder that stops at a failed write (disk full, I/O error, its folder removed: exit
status 3, ``couch_sim.bags.record_watch``) is reported with the reason and the counts it
printed; the room goes on without a recording, or, with ``--stop-on-recorder-failure``,
shuts down as when a node dies (the controller stops, and the drives, unarmed, brake).

With ``--host``, it starts one half of a room on two hosts (``couch_interfaces.hosts``): the
couch's (the drive, bound to the loopback interface; the controller; ``couch_state_relay``;
the recorder) or the console's (the imaging, which sees the table top through the relay;
the replayed tumour positions; a recorder if asked). ``--peer`` is the other host's address;
every node gets the discovery settings of ``RoomHosts.environment``. With ``--discovery
server`` the couch half also runs the Fast DDS discovery server.

Exit status: 0 after a requested shutdown (or ``--for-s``), 1 when a node died, 3 when the
recording failed and the room went on.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import sys
import tempfile
import textwrap
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from couch_interfaces.errors import ContractError
from couch_interfaces.hosts import (
    CONSOLE,
    COUCH,
    DEFAULT_SERVER_PORT,
    DISCOVERY_MODES,
    DISCOVERY_SERVER,
    HOSTS,
    RoomHosts,
)
from couch_interfaces.processes import NodeProcess, find_executable
from couch_sim.bags.record_watch import EXIT_WRITE_FAILED, failure_reason

#: What --help says it does, and its example command line.
_SUMMARY = (
    'Starts the treatment room, one process per node, and supervises it (there is no ros2 '
    'launch in the PyPI wheels): each node gets --ros-args --params-file FILE plus the '
    'chosen model, its output is prefixed with its name, and when a node dies, or on SIGINT'
    ' or SIGTERM, everything shuts down in order. --hardware plant runs couch_plant, '
    '--hardware bridge couch_mock_device behind a pty and couch_bridge. A recorder that '
    'stops at a failed write (disk full) is reported with its reason and the room goes on '
    'without a recording, unless --stop-on-recorder-failure. Exit status 0 after a '
    'requested shutdown (or --for-s), 1 when a node died, 3 when the recording failed and '
    'the room went on.'
)
_EXAMPLE = 'couch_room --hardware bridge --record room_bag --for-s 60'

PACKAGE_DIR = Path(__file__).resolve().parent
DEFAULT_PARAMS = PACKAGE_DIR / 'config' / 'room.yaml'


@dataclass(frozen=True)
class NodeSpec:
    name: str
    package: str
    executable: str
    args: tuple[str, ...] = ()
    ros: bool = True  # takes --ros-args
    essential: bool = True  # the room stops when it dies
    expected_exit: bool = False  # may end by itself (a replay)
    tolerated: bool = False  # its end is reported, and the room goes on (a recorder)


def _bridge_parameter(params: Path, name: str, default: int) -> int:
    import yaml

    data = yaml.safe_load(params.read_text()) or {}
    return int(data.get('couch_bridge', {}).get('ros__parameters', {}).get(name, default))


def bridge_baud(params: Path) -> int:
    """The bridge's line rate in the parameter file (the mock device runs at the same)."""
    return _bridge_parameter(params, 'baud', 115200)


def bridge_priority(params: Path) -> int:
    """The bridge's thread priority in the parameter file (the mock device, the couch's own
    controller, runs at the same)."""
    return _bridge_parameter(params, 'thread_priority', 0)


def room_nodes(model: str, hardware: str, params: Path, work: Path, record: str | None,
               replay: str | None, imaging: bool, controller: bool,
               stop_on_recorder_failure: bool = False) -> list[NodeSpec]:
    """What the room runs, in start order; the recorder's end stops the room only with
    ``stop_on_recorder_failure``."""
    nodes: list[NodeSpec] = []
    if record:
        nodes.append(NodeSpec('couch_record', 'couch_sim', 'couch_record',
                              ('-p', f'output:={record}'),
                              tolerated=not stop_on_recorder_failure))
    if hardware == 'plant':
        nodes.append(NodeSpec('couch_plant', 'couch_sim', 'couch_plant', ('-p', f'model:={model}')))
    else:
        link = work / 'couch_tty'
        nodes.append(NodeSpec('couch_mock_device', 'couch_sim', 'couch_mock_device',
                              ('--port-link', str(link), '--model', model,
                               '--baud', str(bridge_baud(params)),
                               '--thread-priority', str(bridge_priority(params))), ros=False))
        nodes.append(NodeSpec('couch_bridge', 'couch_bridge', 'couch_bridge',
                              ('-p', f'port:={link}', '-p', f'model:={model}')))
    if controller:
        nodes.append(NodeSpec('couch_controller', 'couch_controller', 'couch_controller',
                              ('-p', f'model:={model}')))
    if imaging:
        # With a recorder, the first image waits until it too subscribes to the requests.
        wait = ('-p', f'min_subscribers:={2 if record else 1}')
        nodes.append(NodeSpec('couch_imaging', 'couch_sim', 'couch_imaging', wait))
    if replay:
        nodes.append(replay_spec(replay, record is not None))
    return nodes


#: The nodes of each half of a room on two hosts (the others are left out of that half).
HOST_NODES = {
    COUCH: frozenset({'couch_record', 'couch_plant', 'couch_mock_device', 'couch_bridge',
                      'couch_controller', 'couch_state_relay', 'fast-discovery-server'}),
    CONSOLE: frozenset({'couch_imaging', 'couch_replay', 'couch_record'}),
}
#: The console's nodes see the table top through the couch host's relay.
RELAYED_POSE_REMAP = ('-r', '/couch/table_top_pose:=/couch/relayed/table_top_pose')


def host_nodes(hosts: RoomHosts, specs: Sequence[NodeSpec]) -> list[NodeSpec]:
    """The half of ``specs`` (a one-host room's, ``room_nodes``) that runs on ``hosts.host``,
    with what a two-host room adds: on the couch host the relay of the drive's state (and
    the discovery server if asked), on the console the imaging's view through the relay."""
    mine = [spec for spec in specs if spec.name in HOST_NODES[hosts.host]]
    if hosts.host == COUCH:
        relay = NodeSpec('couch_state_relay', 'couch_controller', 'couch_state_relay')
        at = next((i + 1 for i, s in enumerate(mine) if s.name in ('couch_plant', 'couch_bridge')),
                  len(mine))
        mine.insert(at, relay)
        if hosts.discovery == DISCOVERY_SERVER:
            mine.insert(0, NodeSpec('fast-discovery-server', 'fastrtps', 'fast-discovery-server',
                                    ('-i', '0', '-p', str(hosts.server_port)), ros=False))
    else:
        mine = [NodeSpec(s.name, s.package, s.executable, (*s.args, *RELAYED_POSE_REMAP),
                         s.ros, s.essential, s.expected_exit, s.tolerated)
                if s.name == 'couch_imaging' else s for s in mine]
    return mine


def host_environment(hosts: RoomHosts, spec: NodeSpec) -> dict[str, str]:
    """The environment of one node of a two-host room's half."""
    env = hosts.environment(spec.executable)
    if spec.executable == 'fast-discovery-server':
        env.pop('ROS_DISCOVERY_SERVER', None)  # it is the server
        # The PyPI wheels ship the server's libraries beside the venv's, not on its path (a
        # Jazzy install has them on it already).
        libs = [Path(sys.prefix) / 'lib', *Path(sys.prefix).glob('lib/python*/site-packages/'
                                                               'ros_fastrtps.libs')]
        env['LD_LIBRARY_PATH'] = os.pathsep.join(
            [str(p) for p in libs] + list(filter(None, [env.get('LD_LIBRARY_PATH')])))
    return env


def replay_spec(bag: str, recording: bool) -> NodeSpec:
    """A restamped replay of ``bag`` that ends by itself; with a recorder it waits until
    the recorder subscribes too, so that none of the bag is lost from the recording."""
    wait = ('-p', 'min_subscribers:=2', '-p', 'wait_for_subscribers_s:=15.0') if recording else ()
    return NodeSpec('couch_replay', 'couch_sim', 'couch_replay',
                    ('-p', f'bag:={bag}', '-p', 'restamp:=true', *wait), essential=False,
                    expected_exit=True)


def command(spec: NodeSpec, params: Path) -> list[str]:
    argv = [find_executable(spec.package, spec.executable)]
    if spec.ros:
        return [*argv, '--ros-args', '--params-file', str(params), *spec.args]
    return [*argv, *spec.args]


def describe_end(code: int, lines: Sequence[str]) -> str:
    """How a node ended, for the operator: the signal, or the exit code and, for a recorder
    that stopped at a failed write, the reason and the counts its last line gave."""
    if code < 0:
        return f'killed by signal {-code}'
    reason = failure_reason(lines) if code == EXIT_WRITE_FAILED else None
    if reason is not None:
        return f'exited with code {code}: recording failed: {reason}'
    return f'exited with code {code}'


class Room:
    """The started processes; ``watch()`` until one dies or a stop is asked."""

    def __init__(self, specs: Sequence[NodeSpec], params: Path, echo: bool = True,
                 grace_s: float = 2.0,
                 argv: Callable[[NodeSpec, Path], list[str]] = command,
                 env: Callable[[NodeSpec], dict[str, str]] | None = None) -> None:
        self.specs = list(specs)
        self.params = params
        self.argv = argv  # the command line of a node (tests give stand-ins)
        self.env = env  # the environment of a node (None: the suite's)
        self.processes: dict[str, NodeProcess] = {}
        self.stopping = False
        self.died: tuple[str, int] | None = None
        #: Tolerated nodes that ended, with how (describe_end), in the order they ended.
        self.failed: dict[str, str] = {}
        self.echo = echo
        self.grace_s = grace_s  # after a node died, the others run on this long (the
        # recorder records how the rest of the room reacted), then all stop

    def start(self) -> None:
        for spec in list(self.specs):
            self.add(spec)
            if spec.name == 'couch_mock_device':
                # The bridge opens the pty the device makes: wait until it exists.
                if not self.processes[spec.name].wait_for_line('couch on', 20):
                    raise RuntimeError('couch_mock_device did not start:\n'
                                       + self.processes[spec.name].output())

    def add(self, spec: NodeSpec) -> None:
        """Start one more node of the room (``start()`` starts those given)."""
        if spec not in self.specs:
            self.specs.append(spec)
        self.processes[spec.name] = NodeProcess(
            spec.name, self.argv(spec, self.params),
            env=None if self.env is None else self.env(spec),
            echo=sys.stdout if self.echo else None)
        print(f'couch_room: started {spec.name} (pid {self.processes[spec.name].pid})',
              flush=True)

    def dead(self) -> tuple[str, int] | None:
        """The first node that ended unexpectedly, with its exit code."""
        for spec in self.specs:
            process = self.processes.get(spec.name)
            if process is None or process.returncode is None:
                continue
            if spec.tolerated or (spec.expected_exit and process.returncode == 0):
                continue
            if spec.essential or process.returncode != 0:
                return spec.name, process.returncode
        return None

    def report_tolerated(self) -> list[str]:
        """Report each tolerated node (the recorder) that ended since the last call, once,
        with how it ended; returns their names."""
        ended = []
        for spec in self.specs:
            process = self.processes.get(spec.name)
            if (not spec.tolerated or spec.name in self.failed or process is None
                    or process.returncode is None):
                continue
            code = process.returncode
            if code == 0 and self.stopping:
                continue  # stopped with the room
            process.wait(timeout_s=5.0)  # its last lines read
            self.failed[spec.name] = describe_end(code, list(process.lines))
            then = ('' if self.stopping else '; the room goes on without it '
                    '(--stop-on-recorder-failure stops the room instead)')
            print(f'couch_room: {spec.name} {self.failed[spec.name]}{then}', file=sys.stderr,
                  flush=True)
            ended.append(spec.name)
        return ended

    def stop(self) -> None:
        self.stopping = True
        for spec in reversed(self.specs):
            process = self.processes.get(spec.name)
            if process is not None:
                # SIGTERM: a Ctrl-C early in the room's life finds some nodes still importing,
                # and SIGTERM ends those without a traceback (the others stop cleanly on it).
                process.stop(polite=False)

    def watch(self, until_s: float | None = None, poll_s: float = 0.1,
              done: Callable[[], bool] = lambda: False) -> int:
        deadline = None if until_s is None else time.monotonic() + until_s
        while not self.stopping:
            self.report_tolerated()
            died = self.dead()
            if died is not None:
                name, code = died
                self.processes[name].wait(timeout_s=5.0)  # its last lines read
                how = describe_end(code, list(self.processes[name].lines))
                print(f'couch_room: {name} {how}; shutting the room down in '
                      f'{self.grace_s:.1f} s', file=sys.stderr, flush=True)
                self.died = died
                end = time.monotonic() + self.grace_s
                while not self.stopping and time.monotonic() < end:
                    time.sleep(poll_s)
                self.stop()
                return 1
            if done() or (deadline is not None and time.monotonic() >= deadline):
                break
            time.sleep(poll_s)
        return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog='couch_room', description=textwrap.fill(_SUMMARY, 88),
        epilog=f'example:\n  {_EXAMPLE}', formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--params', type=Path, default=DEFAULT_PARAMS,
                        help='ROS 2 parameter file for every node (default: the packaged one)')
    parser.add_argument('--model', default='hexapod', choices=('tilt_roll', 'hexapod', 'pps'))
    parser.add_argument('--hardware', default='plant', choices=('plant', 'bridge'))
    parser.add_argument('--record', help='record every topic of the suite to this new bag')
    parser.add_argument('--stop-on-recorder-failure', action='store_true',
                        help='when the recorder stops at a failed write (disk full), shut the '
                        'room down as when a node dies (default: report it and go on)')
    parser.add_argument('--replay', help='play this bag (for example a trace) into the room')
    parser.add_argument('--no-imaging', action='store_true')
    parser.add_argument('--no-controller', action='store_true')
    parser.add_argument('--for-s', type=float, help='stop after this long')
    parser.add_argument('--grace-s', type=float, default=2.0,
                        help='when a node dies, let the others run this long before stopping')
    parser.add_argument('--host', choices=HOSTS,
                        help='start this half of a room on two hosts (needs --peer)')
    parser.add_argument('--peer', help="with --host: the other host's IP address on the link")
    parser.add_argument('--discovery', choices=DISCOVERY_MODES, default='static_peers',
                        help='with --host: how the hosts find each other (default: static '
                        'peers; server: a Fast DDS discovery server on the couch host)')
    parser.add_argument('--server-port', type=int, default=DEFAULT_SERVER_PORT,
                        help='with --discovery server: its UDP port')
    args = parser.parse_args(argv)
    if not args.params.is_file():
        print(f'couch_room: no parameter file {args.params}', file=sys.stderr)
        return 2
    hosts = None
    if args.host or args.peer:
        if not (args.host and args.peer):
            print('couch_room: --host and --peer go together', file=sys.stderr)
            return 2
        try:
            hosts = RoomHosts(args.host, args.peer, args.discovery, args.server_port)
        except ContractError as err:
            print(f'couch_room: {err}', file=sys.stderr)
            return 2
    work = Path(tempfile.mkdtemp(prefix='couch-room-'))
    specs = room_nodes(args.model, args.hardware, args.params, work, args.record, args.replay,
                       not args.no_imaging, not args.no_controller,
                       args.stop_on_recorder_failure)
    if hosts is not None:
        specs = host_nodes(hosts, specs)
    room = Room(specs, args.params, grace_s=args.grace_s,
                env=None if hosts is None else (lambda spec: host_environment(hosts, spec)))
    stop = lambda *_: setattr(room, 'stopping', True)  # noqa: E731
    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    code = 0
    try:
        room.start()
        where = '' if hosts is None else (f' on the {hosts.host} host (peer {hosts.peer}, '
                                          f'{hosts.discovery})')
        print(f'couch_room: running{where} ' + ', '.join(s.name for s in specs), flush=True)
        code = room.watch(args.for_s)
    finally:
        room.stop()
        room.report_tolerated()  # one that failed as the room stopped
        shutil.rmtree(work, ignore_errors=True)  # the pty's link
        what = f'{room.died[0]} died' if room.died else 'clean shutdown'
        what += ''.join(f'; {name} {how}' for name, how in room.failed.items())
        print(f'couch_room: stopped ({what}); every process ended', flush=True)
    if code == 0 and room.failed:
        code = EXIT_WRITE_FAILED
    return code


if __name__ == '__main__':
    raise SystemExit(main())
