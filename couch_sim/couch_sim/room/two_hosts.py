"""Two simulated hosts on one machine, joined by one link: the two-host room's test bed.

Each host is a network namespace (``ip netns``) with its own loopback, its own ``/dev/shm``
(a mount namespace with a tmpfs there: Fast DDS's shared-memory transport goes through
``/dev/shm``, and two hosts that shared it would talk without the link) and its own host
name (a UTS namespace). A veth pair is the link, one end in each namespace, addressed
``10.254.0.1`` (console) and ``10.254.0.2`` (couch); each pair of namespaces is a network of
its own, so concurrent beds may use the same addresses. ``cut()`` and ``restore()`` set the
console's end of the link down and up (``ip link set ... down/up``), as a pulled cable.

A host's namespaces are held by one sleeping process (``unshare`` inside ``ip netns exec``);
``command(host, argv)`` prefixes a command line with ``nsenter`` into them, so that any
executable, the suite's or a rogue, runs on that host. As in Mininet, the processes are the
machine's own (same file system, same clock), only their network and ``/dev/shm`` differ.

Root only (``CAP_SYS_ADMIN`` and ``CAP_NET_ADMIN``): ``unavailable()`` says why not.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from couch_interfaces.hosts import CONSOLE, COUCH, HOSTS, STATIC_PEERS, RoomHosts
from couch_interfaces.processes import NodeProcess

#: The hosts' addresses on the link.
ADDRESSES = {CONSOLE: '10.254.0.1', COUCH: '10.254.0.2'}
PREFIX_LENGTH = 24
_READY = 'couch-host-ready'
_SHORT = {CONSOLE: 'cn', COUCH: 'cc'}


def unavailable() -> str | None:
    """Why two hosts cannot be simulated here, or None when they can."""
    if os.geteuid() != 0:
        return 'network namespaces need root (ip netns, unshare, nsenter)'
    for tool in ('ip', 'unshare', 'nsenter', 'mount'):
        if shutil.which(tool) is None:
            return f'{tool} is not installed'
    return None


def _run(*argv: str) -> None:
    done = subprocess.run(argv, capture_output=True, text=True, timeout=20)
    if done.returncode != 0:
        raise RuntimeError(f'{" ".join(argv)} failed ({done.returncode}): '
                           f'{done.stderr.strip()[:500]}')


@dataclass
class TwoHosts:
    """The console and the couch host, joined by a veth; ``up()`` builds them, ``down()``
    removes every namespace, link and process of theirs.

    Args:
        tag: makes the namespaces' and links' names unique on this machine (default: the
            pid); at most 6 characters.
    """

    tag: str = field(default_factory=lambda: str(os.getpid() % 1_000_000))
    discovery: str = STATIC_PEERS
    holders: dict[str, subprocess.Popen[str]] = field(default_factory=dict)
    processes: list[NodeProcess] = field(default_factory=list)
    link_up: bool = False

    def __post_init__(self) -> None:
        if not self.tag.isalnum() or len(self.tag) > 6:
            raise ValueError(f'tag must be at most 6 letters or digits, got {self.tag!r}')

    def namespace(self, host: str) -> str:
        return f'couch-{host}-{self.tag}'

    def interface(self, host: str) -> str:
        return f'cl{_SHORT[host]}{self.tag}'  # at most 15 characters

    @property
    def addresses(self) -> dict[str, str]:
        return dict(ADDRESSES)

    def peer_of(self, host: str) -> str:
        """The other host's address on the link."""
        return ADDRESSES[COUCH if host == CONSOLE else CONSOLE]

    def up(self) -> TwoHosts:
        why = unavailable()
        if why is not None:
            raise RuntimeError(f'cannot simulate two hosts: {why}')
        try:
            self._build()
        except BaseException:
            self.down()
            raise
        return self

    def _build(self) -> None:
        console, couch = self.interface(CONSOLE), self.interface(COUCH)
        for host in HOSTS:
            _run('ip', 'netns', 'add', self.namespace(host))
        _run('ip', 'link', 'add', console, 'type', 'veth', 'peer', 'name', couch)
        for host in HOSTS:
            ns, name = self.namespace(host), self.interface(host)
            _run('ip', 'link', 'set', name, 'netns', ns)
            _run('ip', '-n', ns, 'addr', 'add', f'{ADDRESSES[host]}/{PREFIX_LENGTH}', 'dev', name)
            _run('ip', '-n', ns, 'link', 'set', 'lo', 'up')
            _run('ip', '-n', ns, 'link', 'set', name, 'up')
        self.link_up = True
        for host in HOSTS:
            # The host's own /dev/shm and host name, held by a sleeping process.
            script = (f'mount -t tmpfs -o mode=1777 couch-shm /dev/shm && hostname {host} '
                      f'&& echo {_READY} && exec sleep infinity')
            holder = subprocess.Popen(
                ['ip', 'netns', 'exec', self.namespace(host), 'unshare', '--mount', '--uts',
                 '--propagation', 'private', 'sh', '-c', script],
                stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                text=True, start_new_session=True)
            self.holders[host] = holder
            assert holder.stdout is not None
            line = holder.stdout.readline().strip()
            if line != _READY:
                raise RuntimeError(f'the {host} host did not start: {line[:500]}')

    def command(self, host: str, argv: Sequence[str]) -> list[str]:
        """``argv`` run on ``host``: in its network, mount and UTS namespaces, in the
        present working directory."""
        holder = self.holders[host]
        return ['nsenter', '-t', str(holder.pid), '--net', '--mount', '--uts',
                f'--wd={os.getcwd()}', '--', *argv]

    def start(self, host: str, argv: Sequence[str], name: str | None = None) -> NodeProcess:
        """Run ``argv`` on ``host`` with the environment of a two-host room there
        (``RoomHosts.environment``); ``down()`` stops it."""
        executable = Path(argv[0]).name
        env = RoomHosts(host, self.peer_of(host), self.discovery).environment(executable)
        process = NodeProcess(name or f'{host}:{executable}', self.command(host, argv),
                              env=env, echo=None)
        self.processes.append(process)
        return process

    def stop_processes(self) -> None:
        """Stop every process started on the hosts, the last started first."""
        for process in reversed(self.processes):
            process.stop()
        self.processes.clear()

    def cut(self) -> None:
        """The link down (the console's end: a pulled cable, both sides see it)."""
        _run('ip', '-n', self.namespace(CONSOLE), 'link', 'set', self.interface(CONSOLE), 'down')
        self.link_up = False

    def restore(self) -> None:
        """The link up again."""
        _run('ip', '-n', self.namespace(CONSOLE), 'link', 'set', self.interface(CONSOLE), 'up')
        self.link_up = True

    def down(self) -> None:
        """Remove the hosts: their holders, namespaces and link (deleting a namespace
        deletes its end of the veth, and with it the pair). Processes started on a host
        are stopped first (they hold its namespaces too)."""
        self.stop_processes()
        for holder in self.holders.values():
            if holder.poll() is None:
                holder.kill()
            holder.wait(timeout=5)
            if holder.stdout is not None:
                holder.stdout.close()
        self.holders.clear()
        for host in HOSTS:
            subprocess.run(['ip', 'netns', 'del', self.namespace(host)], capture_output=True,
                           timeout=20)
        # A veth left in the root namespace by a failed build.
        subprocess.run(['ip', 'link', 'del', self.interface(CONSOLE)], capture_output=True,
                       timeout=20)

    def __enter__(self) -> TwoHosts:
        return self.up()

    def __exit__(self, *exc_info: object) -> None:
        self.down()
