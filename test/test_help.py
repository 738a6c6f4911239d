"""Every executable of the suite answers ``--help`` and ``-h`` before it starts anything;
nodes refuse bad ROS arguments, parameters of the wrong type and missing required
parameters with one line and exit status 2 (values outside what a parameter allows:
test_parameters.py).

The executables are read from the five packages' entry points, so a new one is covered
without a change here.
"""

from __future__ import annotations

import importlib
import os
import subprocess
from importlib.metadata import distribution
from pathlib import Path

import pytest

from couch_interfaces.entry import EntryPoint
from couch_interfaces.environment import suite_environment
from couch_interfaces.params import NodeHelp
from couch_interfaces.processes import find_executable

PACKAGES = ('couch_interfaces', 'couch_kinematics', 'couch_controller', 'couch_sim',
            'couch_bridge')
#: Generous: an executable starts in about a second, two of them at once on a busy machine.
TIMEOUT_S = 60.0


def _console_scripts() -> list[tuple[str, str, str]]:
    """(package, executable, module:function) of every console script of the suite: the
    ``main`` of the module an ``EntryPoint`` imports when the script runs."""
    scripts = []
    for package in PACKAGES:
        for entry in distribution(package).entry_points:
            if entry.group == 'console_scripts':
                target = entry.load()
                value = f'{target.module}:main' if isinstance(target, EntryPoint) else entry.value
                scripts.append((package, entry.name, value))
    return sorted(scripts)


SCRIPTS = _console_scripts()


def node_help(entry_point: str) -> NodeHelp | None:
    """The ``HELP`` of a node's module, None for a plain command-line tool."""
    module = importlib.import_module(entry_point.split(':')[0])
    found = getattr(module, 'HELP', None)
    return found if isinstance(found, NodeHelp) else None


def run(package: str, executable: str, *args: str, cwd: Path) -> subprocess.Popen[str]:
    """Start an executable of the suite with the test's ROS environment."""
    env = suite_environment()
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert env['ROS_DOMAIN_ID'] == os.environ['ROS_DOMAIN_ID']
    return subprocess.Popen([find_executable(package, executable), *args], cwd=cwd, env=env,
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def finish(process: subprocess.Popen[str]) -> tuple[int, str, str]:
    try:
        out, err = process.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        process.kill()
        out, err = process.communicate()
        pytest.fail(f'{process.args} did not exit within {TIMEOUT_S} s:\n{out}\n{err}')
    return process.returncode, out, err


def test_the_five_packages_have_the_executables() -> None:
    names = {name for _, name, _ in SCRIPTS}
    assert len(names) >= 18
    assert {'couch_controller', 'couch_plant', 'couch_bridge', 'couch_record'} <= names


@pytest.mark.parametrize(('package', 'executable', 'entry_point'), SCRIPTS,
                         ids=[name for _, name, _ in SCRIPTS])
def test_help_exits_0_before_starting_anything(package: str, executable: str,
                                               entry_point: str, tmp_path: Path) -> None:
    helped = node_help(entry_point)
    code, out, err = finish(run(package, executable, '--help', cwd=tmp_path))
    assert code == 0, (out, err)
    assert executable in out, out
    assert 'example' in out.lower(), out
    assert 'Traceback' not in err, err
    if helped is not None:
        assert helped.executable == executable
        for spec in helped.parameters:
            assert f'  {spec.name} (' in out, (spec.name, out)
    assert list(tmp_path.iterdir()) == [], 'the help created files'


@pytest.mark.parametrize(('package', 'executable'), [('couch_sim', 'couch_plant'),
                                                     ('couch_sim', 'couch_track')])
def test_minus_h_is_the_same_help(package: str, executable: str, tmp_path: Path) -> None:
    """-h is --help, for a node (couch_interfaces.node_support) and for a command-line tool
    (argparse); every executable is one of the two."""
    # Started together: each costs about a second of interpreter start and imports.
    processes = [run(package, executable, flag, cwd=tmp_path) for flag in ('--help', '-h')]
    (code_long, out_long, _), (code_short, out_short, err) = [finish(p) for p in processes]
    assert code_long == code_short == 0, err
    assert out_short == out_long and executable in out_short


def test_help_after_ros_args_is_the_help(tmp_path: Path) -> None:
    code, out, err = finish(run('couch_sim', 'couch_plant', '--ros-args', '-p', 'model:=pps',
                                '--help', cwd=tmp_path))
    assert code == 0, err
    assert out.startswith('usage: couch_plant')
    assert '  publish_rate_hz (float; Hz; default 100.0' in out
    assert list(tmp_path.iterdir()) == []


NODES = [(package, name, entry) for package, name, entry in SCRIPTS if node_help(entry)]


def test_every_executable_but_the_kinematics_cli_starts_through_an_entry_point() -> None:
    """So that a stop while it imports is quiet (couch_interfaces.entry); couch_kinematics
    does not depend on couch_interfaces, and its one tool imports in half a second."""
    direct = set()
    for package in PACKAGES:
        for entry in distribution(package).entry_points:
            if entry.group == 'console_scripts' and not isinstance(entry.load(), EntryPoint):
                direct.add(entry.name)
    assert direct == {'couch_correct'}


def test_every_ros_node_has_a_help() -> None:
    assert {name for _, name, _ in NODES} >= {
        'couch_controller', 'couch_plant', 'couch_ideal_plant', 'couch_imaging',
        'couch_record', 'couch_bridge', 'couch_replay'}


def _one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert 'Traceback' not in err
    return lines[0]


def test_unknown_ros_arguments_give_one_line_and_exit_2(tmp_path: Path) -> None:
    processes = [run('couch_sim', 'couch_plant', '--ros-args', '--bogus', cwd=tmp_path),
                 run('couch_bridge', 'couch_bridge', '--ros-args', '-p', 'port:=x', '--frob',
                     'it', cwd=tmp_path)]
    (code, _, err), (code2, _, err2) = (finish(p) for p in processes)
    assert code == 2
    assert _one_line(err) == ('couch_plant: unknown ROS argument(s) after --ros-args: --bogus;'
                              ' see couch_plant --help')
    assert code2 == 2
    assert '--frob it' in _one_line(err2)
    assert list(tmp_path.iterdir()) == []


def test_a_parameter_of_the_wrong_type_gives_one_line_and_exit_2(tmp_path: Path) -> None:
    """A string or a bool where a number is expected is a type error (an integer for a float
    is not: test_parameters.py)."""
    processes = [
        run('couch_sim', 'couch_plant', '--ros-args', '-p', 'publish_rate_hz:=fast',
            cwd=tmp_path),
        run('couch_sim', 'couch_record', '--ros-args', '-p', 'split_duration_s:=true',
            cwd=tmp_path),
    ]
    (code, _, err), (code2, _, err2) = (finish(p) for p in processes)
    assert code == 2
    line = _one_line(err)
    assert line == ("couch_plant: parameter publish_rate_hz must be a float (Hz), got string "
                    "'fast'; see couch_plant --help")
    assert code2 == 2
    assert 'parameter split_duration_s must be a float (s), got bool True' in _one_line(err2)
    assert list(tmp_path.iterdir()) == [], 'the recorder must not create its bag'


@pytest.mark.parametrize(('package', 'executable', 'parameter', 'example'), [
    ('couch_bridge', 'couch_bridge', 'port', '/dev/ttyUSB0'),
    ('couch_sim', 'couch_replay', 'bag', 'room_bag'),
])
def test_a_missing_required_parameter_says_how_to_give_it(
        package: str, executable: str, parameter: str, example: str, tmp_path: Path) -> None:
    code, _, err = finish(run(package, executable, cwd=tmp_path))
    assert code == 2
    line = _one_line(err)
    assert line.startswith(f'{executable}: parameter {parameter} is required')
    assert f'--ros-args -p {parameter}:={example}' in line


@pytest.mark.parametrize(('package', 'executable', 'entry_point'), NODES,
                         ids=[name for _, name, _ in NODES])
def test_nodes_declare_parameters_only_from_their_spec(package: str, executable: str,
                                                       entry_point: str) -> None:
    """The help cannot drift from the code when no declaration bypasses the spec."""
    module = importlib.import_module(entry_point.split(':')[0])
    source = Path(module.__file__).read_text(encoding='utf-8')
    assert 'declare_parameter(' not in source
    assert 'declare_parameters(self, PARAMETERS' in source
    assert f"super().__init__('{executable}')" in source, 'the node is named as its executable'


@pytest.mark.parametrize(('package', 'executable', 'entry_point'), NODES,
                         ids=[name for _, name, _ in NODES])
def test_node_help_never_initializes_ros(package: str, executable: str, entry_point: str,
                                         monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    import couch_interfaces.node_support as node_support

    def refuse(*_args: object) -> None:
        raise AssertionError('rclpy.init called for --help')

    monkeypatch.setattr(node_support, 'init_ros', refuse)
    module_name, function = entry_point.split(':')
    main = getattr(importlib.import_module(module_name), function)
    for argv in (['--help'], ['-h'], ['--ros-args', '-p', 'model:=pps', '--help']):
        assert main(argv) == 0
        assert capsys.readouterr().out.startswith(f'usage: {executable} ')
