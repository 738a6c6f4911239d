"""A room on two hosts: the console and the couch, and the DDS settings each process needs.

A treatment room has (at least) two computers: the console, where the operator and the
imaging are, and the couch's own computer beside the couch (controller, drive, serial bridge,
recorder). This module writes out, in one place, what each process of either host gets in
its environment (``RoomHosts.environment``); ``couch_room --host console|couch --peer ADDRESS``
and the two-host test bed use it. Plain Python: no rclpy, no clock.

Every process keeps ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (no multicast on the network
card), and reaches the other host only as told:

- **static peers** (the default): each process that talks across the link names the other
  host in ``ROS_STATIC_PEERS``, and discovery is unicast to it (ROS 2's own multi-machine set-up
  for networks without multicast, or where it must not leave the host);
- **a discovery server** (``discovery='server'``): a Fast DDS discovery server runs on the
  couch host (``fast-discovery-server``, UDP port ``server_port``), and every process is its
  client (``ROS_DISCOVERY_SERVER``): the console's at the couch's address, the couch's at
  127.0.0.1.

The couch's drive (``couch_plant``, ``couch_ideal_plant``, ``couch_bridge``) is not on the
network: its participant runs with ``fastdds_drive_profile.xml``, whose only transports are
UDP on the loopback interface and shared memory, and it names no peer. Nothing that arrives
over the link reaches it (a setpoint, a reference pose, an arm, a call of its services); the
controller, on the same host, is the couch host's one door, and what the console sends it is
checked as on one host. The drive's state reaches the console through ``couch_state_relay``
(couch_controller), which republishes it under ``/couch/relayed/``.

On each real host the same environment is what a user sets by hand (README, "A room on two
hosts"): the domain id, the discovery range, the peer, and for the drive its profile.
"""

from __future__ import annotations

import ipaddress
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from couch_interfaces.environment import (
    DISCOVERY_RANGE_VAR,
    FASTDDS2_PROFILES_VAR,
    FASTDDS3_PROFILES_VAR,
    suite_environment,
)
from couch_interfaces.errors import ContractError

#: The two hosts of a room.
CONSOLE, COUCH = 'console', 'couch'
HOSTS = (CONSOLE, COUCH)
#: How the hosts find each other's participants.
STATIC_PEERS, DISCOVERY_SERVER = 'static_peers', 'server'
DISCOVERY_MODES = (STATIC_PEERS, DISCOVERY_SERVER)
STATIC_PEERS_VAR = 'ROS_STATIC_PEERS'
DISCOVERY_SERVER_VAR = 'ROS_DISCOVERY_SERVER'
#: The Fast DDS discovery server's default UDP port (Fast DDS's own default).
DEFAULT_SERVER_PORT = 11811
#: The drive's participant profile: loopback and shared memory only.
DRIVE_PROFILE = Path(__file__).with_name('fastdds_drive_profile.xml')
#: The executables that are a couch's drive: bound to the loopback interface.
DRIVES = frozenset({'couch_plant', 'couch_ideal_plant', 'couch_bridge'})
#: Where the drive's state is republished for the console (couch_state_relay).
RELAYED_PREFIX = '/couch/relayed'


def _address(value: str, what: str) -> str:
    try:
        address = ipaddress.ip_address(value)
    except ValueError:
        raise ContractError(f'{what} must be an IP address, got {value!r:.80}') from None
    if address.is_loopback or address.is_multicast or address.is_unspecified:
        raise ContractError(f'{what} must be the other host\'s address on the link, not '
                            f'{address} (loopback, multicast or unspecified)')
    return str(address)


@dataclass(frozen=True)
class RoomHosts:
    """One host's view of a two-host room.

    Args:
        host: which host this is (``console`` or ``couch``).
        peer: the other host's IP address on the link.
        discovery: ``static_peers`` (default) or ``server``.
        server_port: the discovery server's UDP port (on the couch host).
    """

    host: str
    peer: str
    discovery: str = STATIC_PEERS
    server_port: int = DEFAULT_SERVER_PORT

    def __post_init__(self) -> None:
        if self.host not in HOSTS:
            raise ContractError(f'host must be one of {", ".join(HOSTS)}, got {self.host!r:.80}')
        object.__setattr__(self, 'peer', _address(self.peer, 'the peer'))
        if self.discovery not in DISCOVERY_MODES:
            raise ContractError(f'discovery must be one of {", ".join(DISCOVERY_MODES)}, got '
                                f'{self.discovery!r:.80}')
        if not 1024 <= self.server_port <= 65535:
            raise ContractError(f'the discovery server port must be 1024-65535, got '
                                f'{self.server_port}')

    @property
    def server_address(self) -> str:
        """Where this host's processes find the discovery server: the couch host's own
        loopback on the couch, the couch's address on the console."""
        return '127.0.0.1' if self.host == COUCH else self.peer

    def environment(self, executable: str,
                    base: Mapping[str, str] | None = None) -> dict[str, str]:
        """The environment of ``executable`` on this host: the suite's (``base`` or
        ``os.environ`` with its defaults) with the discovery settings of a two-host room.

        The domain id, the log folder and the room key are kept from ``base``; the discovery
        settings are this module's, whatever ``base`` says (a drive that inherited a peer or
        a profile of the user's would be on the network)."""
        env = suite_environment(base)
        env[DISCOVERY_RANGE_VAR] = 'LOCALHOST'
        env.pop(STATIC_PEERS_VAR, None)
        env.pop(DISCOVERY_SERVER_VAR, None)
        drive = executable in DRIVES
        if drive and self.host == CONSOLE:
            raise ContractError(f'{executable} is a drive: it runs on the couch host, not on '
                                'the console')
        if drive:
            env[FASTDDS2_PROFILES_VAR] = env[FASTDDS3_PROFILES_VAR] = str(DRIVE_PROFILE)
        if self.discovery == DISCOVERY_SERVER:
            env[DISCOVERY_SERVER_VAR] = f'{self.server_address}:{self.server_port}'
        elif not drive:
            env[STATIC_PEERS_VAR] = self.peer
        return env
