"""The dependency graph of the five packages, checked on the source (ast, no imports run)
and against each package.xml.

The packages of a real treatment room (couch_interfaces, couch_kinematics, couch_controller,
couch_bridge) never import couch_sim: they are what a hospital deploys with real hardware.
couch_sim is the simulated room and the one composition root; it depends on all four.
"""

from __future__ import annotations

import ast
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = ('couch_interfaces', 'couch_kinematics', 'couch_controller', 'couch_bridge', 'couch_sim')
ROS = {'rclpy'}

#: Which of our packages each package may import: the real graph, exactly (a package that
#: stops needing a dependency is a change to make here too).
GRAPH = {
    'couch_interfaces': set(),
    'couch_kinematics': set(),
    'couch_controller': {'couch_interfaces', 'couch_kinematics'},
    'couch_bridge': {'couch_interfaces', 'couch_kinematics'},
    'couch_sim': {'couch_interfaces', 'couch_kinematics', 'couch_controller', 'couch_bridge'},
}
DEPLOYABLE = [p for p in OURS if p != 'couch_sim']

#: The rosdep key of each third-party import (the ROS message packages are their own keys).
ROSDEP_KEYS = {
    'rclpy': 'rclpy',
    'numpy': 'python3-numpy',
    'scipy': 'python3-scipy',
    'yaml': 'python3-yaml',
    'numba': 'python3-numba',
    'matplotlib': 'python3-matplotlib',
    'serial': 'python3-serial',
    'tqdm': 'python3-tqdm',
    'launch': 'launch',
    'launch_ros': 'launch_ros',
}
#: Imports with no rosdep key (pip only), which package.xml must name in a comment.
PIP_ONLY = {'rosbags', 'distributed'}

#: The pure cores: no rclpy, testable with plain pytest (conversions may build messages).
PURE_MODULES = [
    'couch_interfaces/couch_interfaces/names.py',
    'couch_interfaces/couch_interfaces/checks.py',
    'couch_interfaces/couch_interfaces/errors.py',
    'couch_interfaces/couch_interfaces/quoting.py',
    'couch_interfaces/couch_interfaces/environment.py',
    'couch_interfaces/couch_interfaces/processes.py',
    'couch_interfaces/couch_interfaces/conversions.py',
    'couch_interfaces/couch_interfaces/params.py',
    'couch_interfaces/couch_interfaces/estop.py',
    # status enums; correction executor and planner, motion supervisor, tracking, prediction
    'couch_interfaces/couch_interfaces/statuses.py',
    'couch_controller/couch_controller/executor.py',
    'couch_controller/couch_controller/errors.py',
    'couch_controller/couch_controller/correction.py',
    'couch_controller/couch_controller/motion.py',
    'couch_controller/couch_controller/tracking.py',
    'couch_controller/couch_controller/prediction.py',
    'couch_controller/couch_controller/tumour_input.py',
    'couch_controller/couch_controller/drive_reports.py',
    'couch_controller/couch_controller/repeats.py',
    'couch_controller/couch_controller/plausibility.py',
    # framing, messages, link protocol, link health, device clock, status plausibility
    'couch_bridge/couch_bridge/errors.py',
    'couch_bridge/couch_bridge/framing.py',
    'couch_bridge/couch_bridge/link.py',
    'couch_bridge/couch_bridge/messages.py',
    'couch_bridge/couch_bridge/health.py',
    'couch_bridge/couch_bridge/device_clock.py',
    'couch_bridge/couch_bridge/plausibility.py',
    # plant core, device engine, trace formats, offline evaluation and studies, fuzz plans
    'couch_sim/couch_sim/errors.py',
    'couch_sim/couch_sim/plant/core.py',
    'couch_sim/couch_sim/plant/kernels.py',
    'couch_sim/couch_sim/plant/mechanics.py',
    'couch_sim/couch_sim/plant/trajectory.py',
    'couch_sim/couch_sim/plant/pid.py',
    'couch_sim/couch_sim/plant/parameters.py',
    'couch_sim/couch_sim/plant/chirp.py',
    'couch_sim/couch_sim/device/engine.py',
    'couch_sim/couch_sim/bags/traces.py',
    'couch_sim/couch_sim/bags/record_watch.py',
    'couch_sim/couch_sim/bags/storage.py',
    'couch_sim/couch_sim/evaluation/evaluate.py',
    'couch_sim/couch_sim/evaluation/references.py',
    'couch_sim/couch_sim/evaluation/study.py',
    'couch_sim/couch_sim/evaluation/study_executors.py',
    'couch_sim/couch_sim/evaluation/study_report.py',
    'couch_sim/couch_sim/evaluation/glitches.py',
    'couch_sim/couch_sim/room/fuzz_inputs.py',
]

#: Cores that take every time as an argument: they import no clock.
CLOCK_FREE_MODULES = [
    'couch_interfaces/couch_interfaces/estop.py',
    'couch_controller/couch_controller/motion.py',
    'couch_controller/couch_controller/tumour_input.py',
    'couch_interfaces/couch_interfaces/statuses.py',
    'couch_controller/couch_controller/executor.py',
    'couch_bridge/couch_bridge/framing.py',
    'couch_bridge/couch_bridge/messages.py',
    'couch_bridge/couch_bridge/health.py',
    'couch_bridge/couch_bridge/device_clock.py',
    'couch_bridge/couch_bridge/plausibility.py',
    'couch_bridge/couch_bridge/link.py',
    'couch_sim/couch_sim/plant/core.py',
    'couch_sim/couch_sim/device/engine.py',
    'couch_sim/couch_sim/evaluation/references.py',
    'couch_sim/couch_sim/room/fuzz_inputs.py',
    'couch_sim/couch_sim/bags/record_watch.py',
    'couch_sim/couch_sim/bags/storage.py',
    'couch_controller/couch_controller/plausibility.py',
    'couch_interfaces/couch_interfaces/quoting.py',
    'couch_sim/couch_sim/evaluation/glitches.py',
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


def _package_imports(package: str) -> set[str]:
    return set().union(*(_imported_top_levels(p) for p in _sources(package))) - {package}


def _exec_depends(package: str) -> set[str]:
    tree = ET.parse(ROOT / package / 'package.xml')
    return {e.text.strip() for e in tree.getroot() if e.tag in ('exec_depend', 'depend') and e.text}


def _ros_message_packages(imports: set[str]) -> set[str]:
    return {m for m in imports if m.endswith(('_msgs', '_interfaces')) and m not in OURS}


@pytest.mark.parametrize('package', OURS)
def test_each_package_imports_exactly_its_part_of_the_graph(package: str) -> None:
    for path in _sources(package):
        ours = (_imported_top_levels(path) & set(OURS)) - {package}
        assert ours <= GRAPH[package], f'{path.relative_to(ROOT)} imports {ours - GRAPH[package]}'
    assert _package_imports(package) & set(OURS) == GRAPH[package]


@pytest.mark.parametrize('package', DEPLOYABLE)
def test_the_deployable_stack_never_depends_on_the_simulator(package: str) -> None:
    assert 'couch_sim' not in _package_imports(package)
    assert 'couch_sim' not in _exec_depends(package)
    assert 'couch_sim' not in (ROOT / package / 'setup.py').read_text()


@pytest.mark.parametrize('package', OURS)
def test_package_xml_declares_what_the_package_imports(package: str) -> None:
    """Every import of ours, every ROS message package and every third-party library with
    a rosdep key is an exec_depend; each of ours that is declared is imported (couch_sim's
    run-time use of the others' executables is covered by the next test)."""
    imports, declared = _package_imports(package), _exec_depends(package)
    needed = (imports & set(OURS)) | _ros_message_packages(imports)
    needed |= {key for module, key in ROSDEP_KEYS.items() if module in imports}
    assert needed <= declared, f'{package}/package.xml lacks {sorted(needed - declared)}'
    assert declared & set(OURS) == GRAPH[package]
    xml = (ROOT / package / 'package.xml').read_text()
    for module in sorted(PIP_ONLY & imports):
        assert module in xml, f'{package}/package.xml does not name its pip-only {module}'


def test_the_room_starts_only_executables_of_packages_it_depends_on() -> None:
    """couch_room and the launch file start executables by package name: each such package
    is couch_sim itself or one of its exec_depends, so an install without it fails at once
    (rosdep, colcon) rather than when the room starts."""
    started = set()
    for path in _sources('couch_sim'):  # the launch file among them
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and node.value in OURS:
                started.add(node.value)
    assert started - {'couch_sim'} <= _exec_depends('couch_sim'), started


def test_kinematics_is_pure() -> None:
    for path in _sources('couch_kinematics'):
        bad = {m for m in _imported_top_levels(path) if m in ROS or m.endswith('_msgs')}
        assert not bad, f'{path.relative_to(ROOT)} imports {bad}'


@pytest.mark.parametrize('module', PURE_MODULES)
def test_pure_modules_do_not_import_rclpy(module: str) -> None:
    assert not _imported_top_levels(ROOT / module) & ROS, f'{module} imports rclpy'


@pytest.mark.parametrize('module', CLOCK_FREE_MODULES)
def test_clock_free_modules_import_no_clock(module: str) -> None:
    assert not _imported_top_levels(ROOT / module) & CLOCKS
