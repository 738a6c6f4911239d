"""The workspace builds with colcon, as on a full Jazzy install.

Every console script of every package lands in ``install/<pkg>/lib/<pkg>/`` (where
``ros2 run`` looks) and every package is registered in the ament index.
"""

from __future__ import annotations

import os
import subprocess
import sys
from configparser import ConfigParser
from importlib import metadata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ['couch_interfaces', 'couch_kinematics', 'couch_controller', 'couch_sim', 'couch_bridge']


def _console_scripts(package: str) -> list[str]:
    dist = metadata.distribution(package)
    return sorted(ep.name for ep in dist.entry_points if ep.group == 'console_scripts')


def test_every_package_declares_its_scripts_directory() -> None:
    for package in PACKAGES:
        cfg = ConfigParser()
        cfg.read(ROOT / package / 'setup.cfg')
        assert cfg['develop']['script_dir'] == f'$base/lib/{package}'
        assert cfg['install']['install_scripts'] == f'$base/lib/{package}'


@pytest.mark.timeout(600)
def test_colcon_build_installs_every_executable_and_index_entry(tmp_path: Path) -> None:
    colcon = Path(sys.executable).parent / 'colcon'
    env = dict(os.environ)
    env['PATH'] = f'{colcon.parent}{os.pathsep}{env.get("PATH", "")}'
    env['COLCON_HOME'] = str(tmp_path / 'colcon_home')
    build = subprocess.run(
        [str(colcon), '--log-base', str(tmp_path / 'log'), 'build',
         '--base-paths', str(ROOT), '--build-base', str(tmp_path / 'build'),
         '--install-base', str(tmp_path / 'install'), '--event-handlers', 'console_direct-'],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600, check=False,
    )
    assert build.returncode == 0, build.stdout[-4000:] + build.stderr[-4000:]
    for package in PACKAGES:
        assert f'Finished <<< {package}' in build.stdout + build.stderr
        prefix = tmp_path / 'install' / package
        marker = prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / package
        assert marker.is_file(), f'{package} is not in the ament index'
        assert (prefix / 'share' / package / 'package.xml').is_file()
        for script in _console_scripts(package):
            exe = prefix / 'lib' / package / script
            assert exe.is_file() and os.access(exe, os.X_OK), f'{exe} missing'
    assert _console_scripts('couch_sim')  # the check above is not vacuous

    # The installed copy runs on its own: the client refuses an unknown joint (exit 2),
    # importing couch_interfaces from the colcon install, not from this checkout.
    site = sorted((tmp_path / 'install').glob('*/lib/python3*/site-packages'))
    # The suite's Fast DDS profile is package data, installed beside environment.py.
    assert sorted((tmp_path / 'install' / 'couch_interfaces').glob(
        'lib/python3*/site-packages/couch_interfaces/fastdds_profile.xml'))
    run_env = dict(env, PYTHONPATH=os.pathsep.join(map(str, site)),
                   AMENT_PREFIX_PATH=os.pathsep.join(
                       str(tmp_path / 'install' / p) for p in PACKAGES))
    probe = subprocess.run(
        [str(tmp_path / 'install' / 'couch_controller' / 'lib' / 'couch_controller'
             / 'couch_send_setpoint'), '--joint-mm', 'nope=1'],
        env=run_env, cwd=tmp_path, capture_output=True, text=True, timeout=60, check=False,
    )
    assert probe.returncode == 2, probe.stderr
    assert "unknown joint 'nope'" in probe.stderr
