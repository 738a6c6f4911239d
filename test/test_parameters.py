"""Parameter values of the nodes: every node refuses a value its spec does not allow at start
(one line, exit 2), takes an integer for a float, and checks changes at run time
(``rcl_interfaces/srv/SetParameters``, as ``ros2 param set`` sends them); and
``declare_parameters``, which does it for them, in-process.

The specs and their messages are unit-tested without ROS in
couch_interfaces/test/test_params.py.
"""

from __future__ import annotations

import math
import statistics
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import ParameterType
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from sensor_msgs.msg import JointState

from couch_interfaces import names, qos
from couch_interfaces.conversions import (
    JointSample,
    joint_state_from_msg,
    joint_state_to_msg,
    status_from_msg,
)
from couch_interfaces.environment import suite_environment
from couch_interfaces.errors import ParameterTypeError, ParameterValueError
from couch_interfaces.node_support import declare_parameters
from couch_interfaces.params import ParameterSpec
from couch_interfaces.processes import NodeProcess, find_executable

#: Generous: a node starts in about a second, here a dozen of them at once on a busy machine.
TIMEOUT_S = 90.0
HEXAPOD = names.joint_names('hexapod')

#: (package, executable, other arguments, bad value, the error after "<executable>: ").
BAD_VALUES = [
    ('couch_controller', 'couch_controller', (), 'predictor:=nope',
     "parameter predictor must be one of none, velocity, ridge, pattern, adaptive, hold, got 'nope'"),
    ('couch_controller', 'couch_controller', (), 'lag_s:=nan',
     'parameter lag_s must be a finite number >= 0 and <= 0.6 s, got nan'),
    ('couch_controller', 'couch_controller', (), 'lag_s:=-1.0',
     'parameter lag_s must be >= 0 and <= 0.6 s, got -1.0'),
    ('couch_controller', 'couch_controller', (), 'following_lag_s:=nan',
     'parameter following_lag_s must be a finite number >= 0 s, got nan'),
    ('couch_controller', 'couch_controller', (), 'following_lag_s:=-1.0',
     'parameter following_lag_s must be >= 0 s, got -1.0'),
    ('couch_controller', 'couch_controller', (), 'lead_fraction:=nan',
     'parameter lead_fraction must be a finite number >= 0 and <= 1.5, got nan'),
    ('couch_controller', 'couch_controller', (), 'guard_memory_s:=nan',
     'parameter guard_memory_s must be a finite number >= 0 and <= 3600 s, got nan'),
    ('couch_controller', 'couch_controller', (), 'guard_warmup_s:=1e9',
     'parameter guard_warmup_s must be >= 0 and <= 3600 s, got 1000000000.0'),
    ('couch_controller', 'couch_controller', (), 'directions:=[banana]',
     "parameter directions[0] must be one of lateral, longitudinal, vertical, got 'banana'"),
    # An integer for a float: converted, then refused for its value, not its type.
    ('couch_controller', 'couch_controller', (), 'tolerance_m:=-1',
     'parameter tolerance_m must be > 0 m, got -1.0'),
    ('couch_sim', 'couch_plant', (), 'publish_rate_hz:=0',
     'parameter publish_rate_hz must be > 0 and <= 1000 Hz, got 0.0'),
    ('couch_sim', 'couch_plant', (), 'max_command_age_s:=nan',
     'parameter max_command_age_s must be a finite number > 0 s, got nan'),
    ('couch_sim', 'couch_plant', (), 'busy_wait_s:=0.01',
     'parameter busy_wait_s must be >= 0 and <= 0.001 s, got 0.01'),
    ('couch_sim', 'couch_imaging', (), 'noise_mm:=nan',
     'parameter noise_mm must be a finite number >= 0 mm, got nan'),
    ('couch_sim', 'couch_imaging', (), 'max_attempts:=0',
     'parameter max_attempts must be >= 1, got 0'),
    ('couch_sim', 'couch_ideal_plant', (), 'max_setpoint_age_s:=0',
     'parameter max_setpoint_age_s must be > 0 s, got 0.0'),
    ('couch_sim', 'couch_record', (), 'storage:=zip',
     "parameter storage must be one of mcap, sqlite3, got 'zip'"),
    ('couch_sim', 'couch_replay', ('bag:=room_bag',), 'rate:=0',
     'parameter rate must be > 0, got 0.0'),
    ('couch_bridge', 'couch_bridge', ('port:=loop://',), 'status_rate_hz:=5000',
     'parameter status_rate_hz must be 0, or 1 to 1000 (outside the rates the protocol '
     'carries), got 5000'),
]


def _start(package: str, executable: str, params: tuple[str, ...],
           cwd: Path) -> subprocess.Popen[str]:
    argv = [find_executable(package, executable), '--ros-args']
    for param in params:
        argv += ['-p', param]
    return subprocess.Popen(argv, cwd=cwd, env=suite_environment(), stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(process: subprocess.Popen[str]) -> tuple[int, str]:
    try:
        _, err = process.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        process.kill()
        _, err = process.communicate()
        return -1, f'did not exit within {TIMEOUT_S} s: {err}'
    return process.returncode, err


def test_every_node_stops_on_a_value_its_parameter_does_not_allow(tmp_path: Path) -> None:
    """Exit 2 and one line that names the parameter, what it allows and the value given; no
    traceback, no file written. The nodes are started together (each costs about a second)."""
    processes = [_start(package, exe, (*other, bad), tmp_path)
                 for package, exe, other, bad, _ in BAD_VALUES]
    failures = []
    for (_, exe, _, bad, message), process in zip(BAD_VALUES, processes):
        code, err = _finish(process)
        lines = [line for line in err.splitlines() if line.strip()]
        wanted = f'{exe}: {message}; see {exe} --help'
        if code != 2 or lines != [wanted] or 'Traceback' in err:
            failures.append(f'{exe} {bad}: exit {code}, wanted 2 and {wanted!r}, got:\n{err}')
    assert not failures, '\n\n'.join(failures)
    assert list(tmp_path.iterdir()) == [], 'a node wrote a file (the recorder its bag?)'


class _ParameterClient:
    """``ros2 param get`` and ``set`` for one node, from the test's own rclpy node."""

    def __init__(self, node: object, spin_until: Callable[..., bool], target: str) -> None:
        self.node, self.spin_until = node, spin_until
        self.setter = node.create_client(  # type: ignore[attr-defined]
            SetParameters, f'/{target}/set_parameters')
        self.getter = node.create_client(  # type: ignore[attr-defined]
            GetParameters, f'/{target}/get_parameters')

    def ready(self) -> bool:
        return self.setter.service_is_ready() and self.getter.service_is_ready()

    def _call(self, client: object, request: object) -> object:
        future = client.call_async(request)  # type: ignore[attr-defined]
        assert self.spin_until(self.node, future.done, 10.0), 'no answer from the node'
        return future.result()

    def set(self, name: str, value: object) -> tuple[bool, str]:
        """(successful, reason) of setting one parameter."""
        request = SetParameters.Request(
            parameters=[Parameter(name, value=value).to_parameter_msg()])
        result = self._call(self.setter, request).results[0]  # type: ignore[attr-defined]
        return result.successful, result.reason

    def get(self, name: str) -> tuple[int, object]:
        """(ParameterType, value) of one parameter."""
        response = self._call(self.getter, GetParameters.Request(names=[name]))
        value = response.values[0]  # type: ignore[attr-defined]
        return value.type, parameter_value_to_python(value)


def test_the_ideal_plant_takes_integers_for_floats_and_checks_changes_at_run_time(
        suite_process: Callable[..., NodeProcess], ros_node: object,
        spin_until: Callable[..., bool], arm_drives: Callable[..., object]) -> None:
    """Integers given for its float parameters at start are taken, as floats (the declared
    type), and work; at run time a value out of range, a wrong type, a change to a
    start-only parameter and a raised setpoint age (a safety bound) are refused with the
    reason, and an accepted rate and lowered setpoint age (integers too) take effect."""
    plant = suite_process('couch_sim', 'couch_ideal_plant', '--ros-args',
                          '-p', 'publish_rate_hz:=50', '-p', 'max_setpoint_age_s:=2')
    node = ros_node
    params = _ParameterClient(node, spin_until, 'couch_ideal_plant')
    stamps_ns: list[int] = []
    positions: list[np.ndarray] = []
    reports: list[str] = []

    def on_state(msg: JointState) -> None:
        sample = joint_state_from_msg(msg, expected_names=HEXAPOD, now_ns=None)
        stamps_ns.append(sample.stamp_ns)
        positions.append(sample.position)

    node.create_subscription(JointState, names.TOPIC_JOINT_STATES, on_state, qos.STATE)
    node.create_subscription(DiagnosticArray, names.TOPIC_DIAGNOSTICS, lambda m: reports.extend(
        status_from_msg(s).message for s in m.status), qos.STATE)
    setpoints = node.create_publisher(JointState, names.TOPIC_SETPOINT, qos.COMMAND)
    assert spin_until(node, lambda: params.ready() and len(stamps_ns) > 10
                      and setpoints.get_subscription_count() > 0, 60), plant.output()
    arm_drives(node, setpoints)

    def period_s(count: int = 6) -> float:
        """The median publishing period over the next ``count`` joint states."""
        start = len(stamps_ns)
        assert spin_until(node, lambda: len(stamps_ns) > start + count, 10), plant.output()
        return statistics.median(np.diff(stamps_ns[start:]) * 1e-9)

    assert params.get('publish_rate_hz') == (ParameterType.PARAMETER_DOUBLE, 50.0)
    assert params.get('max_setpoint_age_s') == (ParameterType.PARAMETER_DOUBLE, 2.0)
    # The rate given took effect: not the default's 10 ms. A timer never fires early, so
    # the period is not shorter than 20 ms (the clock's resolution aside); it is longer when
    # the plant is scheduled late (a median of 37 ms once in CI, the machine busy with the
    # suite), so only a loose upper bound.
    assert 0.018 <= period_s() <= 0.06

    assert params.set('publish_rate_hz', 0.0) == (
        False, 'parameter publish_rate_hz must be > 0 and <= 1000 Hz, got 0.0')
    assert params.set('publish_rate_hz', math.nan) == (
        False, 'parameter publish_rate_hz must be a finite number > 0 and <= 1000 Hz, got nan')
    assert params.set('max_setpoint_age_s', -1) == (
        False, 'parameter max_setpoint_age_s must be > 0 s, got -1.0')
    assert params.set('model', 'pps') == (
        False, 'parameter model is read only at start: restart couch_ideal_plant with '
               '--ros-args -p model:=VALUE to change it')
    successful, reason = params.set('publish_rate_hz', 'fast')
    assert not successful and 'type' in reason, reason
    assert params.get('publish_rate_hz') == (ParameterType.PARAMETER_DOUBLE, 50.0)
    assert params.get('model') == (ParameterType.PARAMETER_STRING, 'hexapod')

    # The rate, given as an integer: stored as a float, and the timer follows.
    assert params.set('publish_rate_hz', 5) == (True, '')
    assert params.get('publish_rate_hz') == (ParameterType.PARAMETER_DOUBLE, 5.0)
    period_s(count=1)  # the last period at the old rate
    assert period_s(count=4) == pytest.approx(0.2, abs=0.05)

    # The setpoint age, a safety bound: a setpoint 1.5 s old is taken at 2 s; the age may be
    # lowered at run time (to 1 s, given as an integer), not raised, and at 1 s a setpoint
    # as old is refused.
    good, later = np.full(len(HEXAPOD), 0.001), np.full(len(HEXAPOD), 0.002)

    def publish_old_setpoint(position: np.ndarray) -> None:
        stamp_ns = node.get_clock().now().nanoseconds - 1_500_000_000  # type: ignore[attr-defined]
        setpoints.publish(joint_state_to_msg(JointSample(HEXAPOD, position, stamp_ns=stamp_ns)))

    # Sent again until taken: this process's arms, at the default policy beside the suite's
    # real-time rooms, lapsed once just before the one setpoint (refused: not armed).
    def taken_again(position: np.ndarray) -> bool:
        if np.array_equal(positions[-1], position):
            return True
        publish_old_setpoint(position)
        return False

    assert spin_until(node, lambda: taken_again(good), 10), plant.output()
    assert params.set('max_setpoint_age_s', 3.0) == (
        False, 'parameter max_setpoint_age_s is a safety bound: at run time it may only be '
               'lowered (now 2 s, asked 3 s); restart couch_ideal_plant with --ros-args -p '
               'max_setpoint_age_s:=3.0 to loosen it')
    assert params.set('max_setpoint_age_s', 1) == (True, '')
    assert params.get('max_setpoint_age_s') == (ParameterType.PARAMETER_DOUBLE, 1.0)
    publish_old_setpoint(later)
    assert spin_until(node, lambda: any('s old' in r for r in reports), 10), (reports,
                                                                              plant.output())
    assert np.array_equal(positions[-1], good)


def test_the_plant_lets_its_command_age_be_lowered_at_run_time_not_raised(
        suite_process: Callable[..., NodeProcess], ros_node: object,
        spin_until: Callable[..., bool]) -> None:
    """max_command_age_s is a safety bound: a change that raises it above its current value
    is refused with the reason (and the value stays), one that lowers it or keeps it is
    taken and applied, and the lowered value is the one a later change must not exceed."""
    plant = suite_process('couch_sim', 'couch_plant', '--ros-args', '-p', 'busy_wait_s:=0.0')
    params = _ParameterClient(ros_node, spin_until, 'couch_plant')
    assert spin_until(ros_node, params.ready, 60), plant.output()

    def refused(now: str, asked: str, given: str) -> tuple[bool, str]:
        return False, (f'parameter max_command_age_s is a safety bound: at run time it may '
                       f'only be lowered (now {now} s, asked {asked} s); restart couch_plant '
                       f'with --ros-args -p max_command_age_s:={given} to loosen it')

    assert params.set('max_command_age_s', 1e9) == refused('0.5', '1e+09', '1e+09')
    assert params.set('max_command_age_s', 0.6) == refused('0.5', '0.6', '0.6')
    assert params.get('max_command_age_s') == (ParameterType.PARAMETER_DOUBLE, 0.5)
    assert params.set('max_command_age_s', 0.5) == (True, '')  # the same value: no loosening
    assert params.set('max_command_age_s', 0.3) == (True, '')
    assert params.get('max_command_age_s') == (ParameterType.PARAMETER_DOUBLE, 0.3)
    assert plant.wait_for_line('max_command_age_s now 0.3 s', 10), plant.output()
    assert params.set('max_command_age_s', 0.4) == refused('0.3', '0.4', '0.4')
    assert params.get('max_command_age_s') == (ParameterType.PARAMETER_DOUBLE, 0.3)


# ---------------------------------------------------------------- declare_parameters in-process

SPECS = (
    ParameterSpec('rate_hz', 100.0, 'rate', unit='Hz', exclusive_minimum=0.0, read_only=False),
    ParameterSpec('gains', (1.0, 2.0), 'gains', min_items=2, max_items=2, read_only=False),
    ParameterSpec('model', 'hexapod', 'model', choices=names.MODEL_NAMES),
)
#: Safety bounds, which may only be tightened at run time.
BOUNDS = (
    ParameterSpec('max_age_s', 0.5, 'age', unit='s', exclusive_minimum=0.0, read_only=False,
                  tightens='down'),
    ParameterSpec('min_hold_s', 1.0, 'hold', unit='s', minimum=0.0, read_only=False,
                  tightens='up'),
)


@pytest.fixture
def make_node() -> Iterator[Callable[..., Node]]:
    """``make_node(*overrides)``: an rclpy node of its own context, without services."""
    contexts: list[rclpy.Context] = []
    nodes: list[Node] = []

    def make(*overrides: Parameter) -> Node:
        context = rclpy.Context()
        rclpy.init(context=context)
        contexts.append(context)
        nodes.append(Node('couch_params_probe', context=context, enable_rosout=False,
                          start_parameter_services=False, parameter_overrides=list(overrides)))
        return nodes[-1]

    yield make
    for node in nodes:
        node.destroy_node()
    for context in contexts:
        context.try_shutdown()


def test_integers_given_for_floats_are_declared_as_floats(make_node: Callable[..., Node]) -> None:
    changes: list[dict[str, object]] = []
    node = make_node(Parameter('rate_hz', value=250), Parameter('gains', value=[3, 4]))
    values = declare_parameters(node, SPECS, on_change=changes.append)
    assert values == {'rate_hz': 250.0, 'gains': (3.0, 4.0), 'model': 'hexapod'}
    assert type(values['rate_hz']) is float
    assert node.get_parameter('rate_hz').type_ is Parameter.Type.DOUBLE
    assert node.get_parameter('gains').type_ is Parameter.Type.DOUBLE_ARRAY
    assert node.describe_parameter('rate_hz').additional_constraints == (
        'allowed: > 0 Hz; can be changed at run time')
    assert node.describe_parameter('model').additional_constraints == (
        'allowed: one of tilt_roll, hexapod, pps; read at start only')
    assert changes == []


@pytest.mark.parametrize(('override', 'error', 'message'), [
    (Parameter('rate_hz', value='fast'), ParameterTypeError,
     "parameter rate_hz must be a float (Hz), got string 'fast'"),
    (Parameter('rate_hz', value=0), ParameterValueError,
     'parameter rate_hz must be > 0 Hz, got 0.0'),
    (Parameter('gains', value=[1.0]), ParameterValueError,
     'parameter gains must have 2 values, got [1.0]'),
    (Parameter('model', value='couch'), ParameterValueError,
     "parameter model must be one of tilt_roll, hexapod, pps, got 'couch'"),
])
def test_a_bad_value_at_start_raises_the_parameter_error(
        make_node: Callable[..., Node], override: Parameter, error: type[Exception],
        message: str) -> None:
    with pytest.raises(error) as raised:
        declare_parameters(make_node(override), SPECS, on_change=lambda _: None)
    assert str(raised.value) == message


def test_a_parameter_changeable_at_run_time_needs_on_change(
        make_node: Callable[..., Node]) -> None:
    with pytest.raises(ValueError, match='couch_params_probe: rate_hz, gains can be changed at '
                                         'run time, but no on_change applies a change'):
        declare_parameters(make_node(), SPECS)


def test_changes_are_checked_and_the_accepted_ones_passed_on(
        make_node: Callable[..., Node]) -> None:
    changes: list[dict[str, object]] = []
    node = make_node()
    declare_parameters(node, SPECS, on_change=changes.append)

    def reasons(*params: Parameter) -> list[str]:
        return [r.reason for r in node.set_parameters(list(params)) if not r.successful]

    assert reasons(Parameter('rate_hz', value=-5.0)) == [
        'parameter rate_hz must be > 0 Hz, got -5.0']
    assert reasons(Parameter('gains', value=[1.0, math.inf])) == [
        'parameter gains[1] must be a finite number, got inf']
    assert reasons(Parameter('model', value='pps')) == [
        'parameter model is read only at start: restart couch_params_probe with --ros-args '
        '-p model:=VALUE to change it']
    assert 'type' in reasons(Parameter('rate_hz', value=True))[0]
    assert changes == []
    assert node.get_parameter('rate_hz').value == 100.0

    assert reasons(Parameter('rate_hz', value=5), Parameter('gains', value=[0, 1])) == []
    assert changes == [{'rate_hz': 5.0}, {'gains': (0.0, 1.0)}]
    assert node.get_parameter('rate_hz').type_ is Parameter.Type.DOUBLE
    result = node.set_parameters_atomically([Parameter('rate_hz', value=7.5),
                                             Parameter('gains', value=[2.0, 3.0])])
    assert result.successful
    assert changes[-1] == {'rate_hz': 7.5, 'gains': (2.0, 3.0)}


def test_a_safety_bound_may_be_tightened_at_run_time_not_loosened(
        make_node: Callable[..., Node]) -> None:
    """Against the current value, each parameter of a SetParameters request on its own; an
    atomic request is refused whole when one of its changes loosens a bound."""
    changes: list[dict[str, object]] = []
    node = make_node()
    declare_parameters(node, SPECS + BOUNDS, on_change=changes.append)
    assert node.describe_parameter('max_age_s').additional_constraints == (
        'allowed: > 0 s; can be changed at run time, only lowered')
    assert node.describe_parameter('min_hold_s').additional_constraints == (
        'allowed: >= 0 s; can be changed at run time, only raised')

    def reasons(*params: Parameter) -> list[str]:
        return [r.reason for r in node.set_parameters(list(params)) if not r.successful]

    assert reasons(Parameter('max_age_s', value=1e9)) == [
        'parameter max_age_s is a safety bound: at run time it may only be lowered (now 0.5 s, '
        'asked 1e+09 s); restart couch_params_probe with --ros-args -p max_age_s:=1e+09 to '
        'loosen it']
    assert reasons(Parameter('min_hold_s', value=0)) == [
        'parameter min_hold_s is a safety bound: at run time it may only be raised (now 1 s, '
        'asked 0 s); restart couch_params_probe with --ros-args -p min_hold_s:=0.0 to loosen '
        'it']
    # A bad value is refused for its value first.
    assert reasons(Parameter('max_age_s', value=math.nan)) == [
        'parameter max_age_s must be a finite number > 0 s, got nan']
    assert changes == []

    # The same value, and tightened ones (an integer too); each change of a request is
    # checked against the value the one before left.
    assert reasons(Parameter('max_age_s', value=0.5), Parameter('min_hold_s', value=2)) == []
    assert reasons(Parameter('max_age_s', value=0.3), Parameter('max_age_s', value=0.4)) == [
        'parameter max_age_s is a safety bound: at run time it may only be lowered (now 0.3 s, '
        'asked 0.4 s); restart couch_params_probe with --ros-args -p max_age_s:=0.4 to loosen '
        'it']
    assert changes == [{'max_age_s': 0.5}, {'min_hold_s': 2.0}, {'max_age_s': 0.3}]
    assert node.get_parameter('max_age_s').value == 0.3

    # Atomic: refused whole for one loosening change, taken whole otherwise.
    result = node.set_parameters_atomically([Parameter('rate_hz', value=5.0),
                                             Parameter('max_age_s', value=0.2),
                                             Parameter('min_hold_s', value=1.5)])
    assert not result.successful
    assert result.reason.startswith('parameter min_hold_s is a safety bound: at run time it '
                                    'may only be raised (now 2 s, asked 1.5 s)')
    assert [node.get_parameter(n).value for n in ('rate_hz', 'max_age_s', 'min_hold_s')] == [
        100.0, 0.3, 2.0]
    result = node.set_parameters_atomically([Parameter('rate_hz', value=5.0),
                                             Parameter('max_age_s', value=0.2),
                                             Parameter('min_hold_s', value=3.0)])
    assert result.successful
    assert changes[-1] == {'rate_hz': 5.0, 'max_age_s': 0.2, 'min_hold_s': 3.0}
