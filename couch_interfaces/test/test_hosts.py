"""The discovery settings of a room on two hosts (couch_interfaces.hosts)."""

from __future__ import annotations

import pytest

from couch_interfaces.environment import FASTDDS2_PROFILES_VAR, FASTDDS3_PROFILES_VAR
from couch_interfaces.errors import ContractError
from couch_interfaces.hosts import (
    DISCOVERY_SERVER_VAR,
    DRIVE_PROFILE,
    STATIC_PEERS_VAR,
    RoomHosts,
)

BASE = {'ROS_DOMAIN_ID': '7', 'ROS_LOG_DIR': '/tmp/logs', 'COUCH_ROOM_KEY_FILE': '/k',
        # What a user's shell may carry: none of it may reach a drive.
        'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET', STATIC_PEERS_VAR: '192.168.1.9',
        DISCOVERY_SERVER_VAR: '192.168.1.9:11811', FASTDDS2_PROFILES_VAR: '/my/profile.xml'}


def test_static_peers_name_the_other_host_and_keep_the_rest_of_the_environment() -> None:
    console = RoomHosts('console', '10.0.0.2').environment('couch_imaging', BASE)
    assert console[STATIC_PEERS_VAR] == '10.0.0.2'
    assert console['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert DISCOVERY_SERVER_VAR not in console
    assert console['ROS_DOMAIN_ID'] == '7' and console['COUCH_ROOM_KEY_FILE'] == '/k'
    assert console[FASTDDS2_PROFILES_VAR] == '/my/profile.xml'  # the user's, off the drive
    controller = RoomHosts('couch', '10.0.0.1').environment('couch_controller', BASE)
    assert controller[STATIC_PEERS_VAR] == '10.0.0.1'


@pytest.mark.parametrize('drive', ['couch_plant', 'couch_ideal_plant', 'couch_bridge'])
@pytest.mark.parametrize('discovery', ['static_peers', 'server'])
def test_a_drive_names_no_peer_and_runs_with_the_loopback_profile(drive: str,
                                                                  discovery: str) -> None:
    env = RoomHosts('couch', '10.0.0.1', discovery).environment(drive, BASE)
    assert STATIC_PEERS_VAR not in env
    assert env[FASTDDS2_PROFILES_VAR] == env[FASTDDS3_PROFILES_VAR] == str(DRIVE_PROFILE)
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    if discovery == 'server':
        assert env[DISCOVERY_SERVER_VAR] == '127.0.0.1:11811'
    else:
        assert DISCOVERY_SERVER_VAR not in env
    profile = DRIVE_PROFILE.read_text()
    assert '<address>127.0.0.1</address>' in profile
    assert '<useBuiltinTransports>false</useBuiltinTransports>' in profile


def test_with_a_discovery_server_every_process_is_its_client() -> None:
    console = RoomHosts('console', '10.0.0.2', 'server', 12000).environment('couch_imaging', BASE)
    assert console[DISCOVERY_SERVER_VAR] == '10.0.0.2:12000'
    assert STATIC_PEERS_VAR not in console
    couch = RoomHosts('couch', '10.0.0.1', 'server', 12000).environment('couch_record', BASE)
    assert couch[DISCOVERY_SERVER_VAR] == '127.0.0.1:12000'


def test_a_drive_on_the_console_is_refused() -> None:
    with pytest.raises(ContractError, match='couch_plant is a drive: it runs on the couch host'):
        RoomHosts('console', '10.0.0.2').environment('couch_plant', BASE)


@pytest.mark.parametrize(('host', 'peer', 'discovery', 'port', 'message'), [
    ('operator', '10.0.0.2', 'static_peers', 11811, 'host must be one of console, couch'),
    ('console', 'couch.local', 'static_peers', 11811, 'the peer must be an IP address'),
    ('console', '127.0.0.1', 'static_peers', 11811, 'not 127.0.0.1 (loopback'),
    ('console', '239.255.0.1', 'static_peers', 11811, 'multicast'),
    ('console', '0.0.0.0', 'static_peers', 11811, 'unspecified'),
    ('console', '10.0.0.2', 'multicast', 11811, 'discovery must be one of static_peers, server'),
    ('console', '10.0.0.2', 'server', 80, 'port must be 1024-65535'),
    ('console', '10.0.0.2' + 'x' * 10_000, 'server', 11811, 'the peer must be an IP address'),
])
def test_bad_settings_are_refused_with_the_reason(host: str, peer: str, discovery: str,
                                                  port: int, message: str) -> None:
    with pytest.raises(ContractError, match=message.replace('(', r'\(')) as caught:
        RoomHosts(host, peer, discovery, port)
    assert len(str(caught.value)) < 300
