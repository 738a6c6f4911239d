"""The suite's environment defaults: localhost discovery, a writable log folder, one BLAS
thread and the suite's Fast DDS profile."""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from couch_interfaces.entry import EntryPoint
from couch_interfaces.environment import (
    FASTDDS_PROFILE,
    apply_suite_defaults,
    default_log_dir,
    suite_environment,
)


def test_discovery_defaults_to_localhost() -> None:
    env = suite_environment({'HOME': '/nonexistent'})
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'


def test_empty_discovery_range_counts_as_unset() -> None:
    env = suite_environment({'ROS_AUTOMATIC_DISCOVERY_RANGE': '', 'ROS_LOG_DIR': '/x'})
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'


def test_user_choices_are_kept() -> None:
    base = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET', 'ROS_LOG_DIR': '/my/logs',
            'OPENBLAS_NUM_THREADS': '4', 'FASTRTPS_DEFAULT_PROFILES_FILE': '/my/profile.xml',
            'FASTDDS_DEFAULT_PROFILES_FILE': '/my/profile3.xml', 'A': 'b'}
    assert suite_environment(base) == base


def test_blas_runs_one_thread_unless_the_user_asks_for_more() -> None:
    assert suite_environment({'HOME': '/nonexistent'})['OPENBLAS_NUM_THREADS'] == '1'
    assert suite_environment({'OPENBLAS_NUM_THREADS': ''})['OPENBLAS_NUM_THREADS'] == '1'


def test_an_executable_sets_the_blas_default_before_its_module_loads(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The executable's module sees the default as it is imported (numpy would read it then).
    (tmp_path / 'couch_probe_entry.py').write_text(
        'import os\nSEEN = os.environ.get("OPENBLAS_NUM_THREADS")\n'
        'def main():\n    return 7 if SEEN == "1" else 3\n')
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delenv('OPENBLAS_NUM_THREADS', raising=False)
    assert EntryPoint('couch_probe_entry', 'couch_probe')() == 7
    assert os.environ['OPENBLAS_NUM_THREADS'] == '1'
    monkeypatch.setenv('OPENBLAS_NUM_THREADS', '2')  # the user's choice is kept
    assert EntryPoint('couch_probe_entry', 'couch_probe')() == 7  # (already imported)
    assert os.environ['OPENBLAS_NUM_THREADS'] == '2'


def test_base_is_not_modified() -> None:
    base = {'HOME': '/nonexistent'}
    suite_environment(base)
    assert base == {'HOME': '/nonexistent'}


def test_log_dir_is_ros_home_when_writable(tmp_path: Path) -> None:
    assert default_log_dir({'ROS_HOME': str(tmp_path)}) == str(tmp_path / 'log')
    assert default_log_dir({'HOME': str(tmp_path)}) == str(tmp_path / '.ros' / 'log')


def test_log_dir_falls_back_when_home_cannot_hold_it(tmp_path: Path) -> None:
    home = tmp_path / 'home_is_a_file'
    home.write_text('')
    assert 'couch-ros-log-' in default_log_dir({'HOME': str(home)})


def test_log_dir_falls_back_without_home() -> None:
    assert 'couch-ros-log-' in default_log_dir({'HOME': '/proc/no-such-home'})


def test_apply_sets_this_process(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv('ROS_AUTOMATIC_DISCOVERY_RANGE', raising=False)
    monkeypatch.setenv('ROS_LOG_DIR', '/tmp/x')
    apply_suite_defaults()
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert os.environ['ROS_LOG_DIR'] == '/tmp/x'


def test_fast_dds_reads_the_suite_profile_unless_the_user_names_one() -> None:
    env = suite_environment({'HOME': '/nonexistent'})
    assert Path(env['FASTRTPS_DEFAULT_PROFILES_FILE']) == FASTDDS_PROFILE
    assert Path(env['FASTDDS_DEFAULT_PROFILES_FILE']) == FASTDDS_PROFILE
    assert FASTDDS_PROFILE.is_file()
    assert suite_environment({'FASTRTPS_DEFAULT_PROFILES_FILE': ''})[
        'FASTRTPS_DEFAULT_PROFILES_FILE'] == str(FASTDDS_PROFILE)
    # The user's file, named in the variable of either version, is the one both name: Jazzy's
    # Fast DDS 2 reads only FASTRTPS_DEFAULT_PROFILES_FILE.
    for var in ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE'):
        env = suite_environment({var: '/my/profile.xml'})
        assert env['FASTRTPS_DEFAULT_PROFILES_FILE'] == '/my/profile.xml'
        assert env['FASTDDS_DEFAULT_PROFILES_FILE'] == '/my/profile.xml'


def test_the_profile_announces_every_half_second_and_keeps_the_default_lease() -> None:
    ns = {'dds': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    participants = ET.parse(FASTDDS_PROFILE).getroot().findall(
        'dds:profiles/dds:participant', ns)
    assert [p.get('is_default_profile') for p in participants] == ['true']
    discovery = participants[0].find('dds:rtps/dds:builtin/dds:discovery_config', ns)
    assert discovery is not None
    announcement = discovery.find('dds:leaseAnnouncement', ns)
    assert announcement is not None
    period_s = (int(announcement.findtext('dds:sec', '0', ns))
                + int(announcement.findtext('dds:nanosec', '0', ns)) * 1e-9)
    assert period_s == pytest.approx(0.5)
    # The lease (Fast DDS's 20 s) must stay well above the announcement period, or a
    # participant on a busy machine would be dropped between two announcements.
    assert discovery.find('dds:leaseDuration', ns) is None
