"""Every process of the suite runs with localhost-only discovery and the suite's Fast DDS
profile unless the user says otherwise."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest

from couch_interfaces.environment import FASTDDS_PROFILE
from couch_interfaces.processes import NodeProcess


def _environ_of(pid: int) -> dict[str, str]:
    raw = Path(f'/proc/{pid}/environ').read_bytes()
    return dict(item.split('=', 1) for item in raw.decode().split('\0') if '=' in item)


def _parent_env_without_range() -> dict[str, str]:
    env = dict(os.environ)
    env.pop('ROS_AUTOMATIC_DISCOVERY_RANGE', None)
    return env


def test_node_started_with_the_variable_unset_uses_localhost(
    suite_process: Callable[..., NodeProcess], tmp_path: Path
) -> None:
    # The node's own main() sets the default, whoever starts it.
    env = _parent_env_without_range()
    env['ROS_LOG_DIR'] = str(tmp_path)
    plant = suite_process('couch_sim', 'couch_ideal_plant', env=env)
    # Read /proc only once the child has exec'd (before that it shows the parent's copy).
    assert plant.wait_for_line('discovery range LOCALHOST', timeout_s=30), plant.output()
    assert 'ROS_AUTOMATIC_DISCOVERY_RANGE' not in _environ_of(plant.pid)


def test_a_node_loads_the_suite_profile_and_fast_dds_reads_a_users_own(
    suite_process: Callable[..., NodeProcess], tmp_path: Path
) -> None:
    # Set by the node's own main(), read by Fast DDS when rclpy creates the participant.
    env = dict(os.environ)
    env.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)
    env.pop('FASTDDS_DEFAULT_PROFILES_FILE', None)
    plant = suite_process('couch_sim', 'couch_ideal_plant', env=env)
    assert plant.wait_for_line(f'Fast DDS profile {FASTDDS_PROFILE}', timeout_s=30), \
        plant.output()
    assert 'XMLPARSER' not in plant.output()  # Fast DDS parsed it (it logs before the node)
    plant.stop()
    # A user's own file, named in Fast DDS 3's variable only, is the one Jazzy's Fast DDS
    # reads: a file it cannot parse shows that it read it.
    mine = tmp_path / 'mine.xml'
    mine.write_text(FASTDDS_PROFILE.read_text().replace('<sec>0</sec>', '<sec>zero</sec>'))
    env['FASTDDS_DEFAULT_PROFILES_FILE'] = str(mine)
    other = suite_process('couch_sim', 'couch_ideal_plant', env=env)
    assert other.wait_for_line(f'Fast DDS profile {mine}', timeout_s=30), other.output()
    assert 'XMLPARSER' in other.output(), other.output()


def test_launcher_gives_children_localhost(
    suite_process: Callable[..., NodeProcess], monkeypatch: pytest.MonkeyPatch
) -> None:
    # NodeProcess (used by the demo and the launcher) puts it in the child's environment.
    monkeypatch.delenv('ROS_AUTOMATIC_DISCOVERY_RANGE')
    plant = suite_process('couch_sim', 'couch_ideal_plant')
    # Read /proc only once the child has exec'd (before that it shows the parent's copy).
    assert plant.wait_for_line('discovery range LOCALHOST', timeout_s=30), plant.output()
    assert _environ_of(plant.pid)['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'


def test_user_choice_is_kept(suite_process: Callable[..., NodeProcess]) -> None:
    # OFF (no discovery at all) is the one other value that is safe to try here.
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='OFF')
    plant = suite_process('couch_sim', 'couch_ideal_plant', env=env)
    assert plant.wait_for_line('discovery range OFF', timeout_s=30), plant.output()
    client_env = dict(os.environ)
    client = suite_process(
        'couch_controller', 'couch_send_setpoint', '--joint-mm', 'base_leg_1=1',
        '--timeout-s', '2', env=client_env,
    )
    assert client.wait(timeout_s=60) == 1  # the OFF plant is not discovered
