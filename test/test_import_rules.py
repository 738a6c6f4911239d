"""The import directions of DESIGN.md, checked on the source (ast, no imports run)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = {'couch_interfaces', 'couch_kinematics', 'couch_controller', 'couch_sim', 'couch_bridge'}
ROS = {'rclpy'}

#: Which of our packages each package may import.
ALLOWED = {
    'couch_interfaces': set(),
    'couch_kinematics': set(),
    'couch_sim': {'couch_interfaces', 'couch_kinematics'},
    'couch_controller': {'couch_interfaces', 'couch_kinematics', 'couch_sim'},
    'couch_bridge': {'couch_interfaces', 'couch_sim'},
}

#: Modules that must stay free of rclpy (pure cores), besides all of couch_kinematics.
PURE_MODULES = [
    'couch_interfaces/couch_interfaces/names.py',
    'couch_interfaces/couch_interfaces/checks.py',
    'couch_interfaces/couch_interfaces/errors.py',
    'couch_interfaces/couch_interfaces/environment.py',
    'couch_interfaces/couch_interfaces/processes.py',
    'couch_interfaces/couch_interfaces/conversions.py',
    'couch_interfaces/couch_interfaces/params.py',
    'couch_interfaces/couch_interfaces/estop.py',
    'couch_interfaces/couch_interfaces/statuses.py',
    'couch_controller/couch_controller/executor.py',
    'couch_controller/couch_controller/errors.py',
    'couch_bridge/couch_bridge/errors.py',
    'couch_bridge/couch_bridge/framing.py',
    'couch_bridge/couch_bridge/messages.py',
    'couch_bridge/couch_bridge/health.py',
    'couch_sim/couch_sim/fuzz_inputs.py',
]

#: Cores that take every time as an argument: they import no clock.
CLOCK_FREE_MODULES = [
    'couch_interfaces/couch_interfaces/estop.py',
    'couch_interfaces/couch_interfaces/statuses.py',
    'couch_controller/couch_controller/executor.py',
    'couch_sim/couch_sim/fuzz_inputs.py',
    'couch_bridge/couch_bridge/framing.py',
    'couch_bridge/couch_bridge/messages.py',
    'couch_bridge/couch_bridge/health.py',
]
CLOCKS = {'time', 'datetime'}


def _imported_top_levels(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {alias.name.split('.')[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module.split('.')[0])
    return found


def _sources(package: str) -> list[Path]:
    return sorted((ROOT / package / package).rglob('*.py'))


@pytest.mark.parametrize('package', sorted(ALLOWED))
def test_package_imports_only_what_it_may(package: str) -> None:
    for path in _sources(package):
        ours = (_imported_top_levels(path) & OURS) - {package}
        assert ours <= ALLOWED[package], f'{path.relative_to(ROOT)} imports {ours - ALLOWED[package]}'


def test_kinematics_is_pure() -> None:
    for path in _sources('couch_kinematics'):
        bad = {m for m in _imported_top_levels(path) if m in ROS or m.endswith('_msgs')}
        assert not bad, f'{path.relative_to(ROOT)} imports {bad}'


@pytest.mark.parametrize('module', PURE_MODULES)
def test_pure_modules_do_not_import_rclpy(module: str) -> None:
    assert not _imported_top_levels(ROOT / module) & ROS


@pytest.mark.parametrize('module', CLOCK_FREE_MODULES)
def test_clock_free_modules_import_no_clock(module: str) -> None:
    assert not _imported_top_levels(ROOT / module) & CLOCKS
