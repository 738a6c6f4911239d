"""The two halves of a room on two hosts (couch_sim.room.launcher.host_nodes)."""

from __future__ import annotations

from pathlib import Path

from couch_interfaces.hosts import DRIVE_PROFILE, RoomHosts
from couch_sim.room.launcher import (
    DEFAULT_PARAMS,
    RELAYED_POSE_REMAP,
    host_environment,
    host_nodes,
    room_nodes,
)


def _names(host: str, hardware: str, discovery: str = 'static_peers') -> list[str]:
    specs = room_nodes('hexapod', hardware, DEFAULT_PARAMS, Path('/tmp/w'), 'bag', 'trace',
                       True, True)
    return [s.name for s in host_nodes(RoomHosts(host, '10.0.0.9', discovery), specs)]


def test_the_couch_half_has_the_drive_the_controller_the_relay_and_the_recorder() -> None:
    assert _names('couch', 'plant') == ['couch_record', 'couch_plant', 'couch_state_relay',
                                        'couch_controller']
    assert _names('couch', 'bridge') == ['couch_record', 'couch_mock_device', 'couch_bridge',
                                         'couch_state_relay', 'couch_controller']
    assert _names('couch', 'plant', 'server')[0] == 'fast-discovery-server'


def test_the_console_half_has_the_imaging_through_the_relay_and_the_tumour_source() -> None:
    assert _names('console', 'plant') == ['couch_record', 'couch_imaging', 'couch_replay']
    specs = room_nodes('hexapod', 'plant', DEFAULT_PARAMS, Path('/tmp/w'), None, None, True, True)
    imaging = next(s for s in host_nodes(RoomHosts('console', '10.0.0.9'), specs)
                   if s.name == 'couch_imaging')
    assert imaging.args[-2:] == RELAYED_POSE_REMAP


def test_each_node_gets_its_hosts_environment() -> None:
    hosts = RoomHosts('couch', '10.0.0.1', 'server')
    specs = {s.name: s for s in host_nodes(hosts, room_nodes(
        'hexapod', 'plant', DEFAULT_PARAMS, Path('/tmp/w'), None, None, False, True))}
    assert host_environment(hosts, specs['couch_plant'])['FASTRTPS_DEFAULT_PROFILES_FILE'] == \
        str(DRIVE_PROFILE)
    server = host_environment(hosts, specs['fast-discovery-server'])
    assert 'ROS_DISCOVERY_SERVER' not in server and 'lib' in server['LD_LIBRARY_PATH']
    assert host_environment(hosts, specs['couch_controller'])['ROS_DISCOVERY_SERVER'] == \
        '127.0.0.1:11811'
