"""couch_interfaces.params: parameter specs, their constraints and the help text, without ROS."""

from __future__ import annotations

import array
import math

import pytest

from couch_interfaces.errors import ParameterTypeError, ParameterValueError
from couch_interfaces.params import (
    NodeHelp,
    ParameterSpec,
    check_tightening,
    check_value,
    coerce_value,
    format_help,
    format_value,
    wants_help,
)

SPECS = (
    ParameterSpec('port', '', 'serial port', required=True, example='/dev/ttyUSB0'),
    ParameterSpec('rate_hz', 250.0, 'publishing rate', unit='Hz', exclusive_minimum=0.0,
                  maximum=1000.0, read_only=False),
    ParameterSpec('topics', ['a', 'b'], 'topics'),
    ParameterSpec('zones', '[]', 'a YAML list in a string'),
)
HELP = NodeHelp('couch_x', 'Does   x\nwell.', SPECS, 'couch_x --ros-args -p port:=loop://')


def _absolute(topic: str) -> str | None:
    return None if topic.startswith('/') else 'relative'


#: Specs with each kind of constraint, as the nodes use them.
LAG = ParameterSpec('lag_s', 0.2, 'latency', unit='s', minimum=0.0, maximum=0.6)
RATE = ParameterSpec('publish_rate_hz', 250.0, 'rate', unit='Hz', exclusive_minimum=0.0,
                     maximum=1000.0)
PREDICTOR = ParameterSpec('predictor', 'pattern', 'forecast',
                          choices=('none', 'velocity', 'ridge', 'pattern', 'hold'))
DIRECTIONS = ParameterSpec('directions', ('longitudinal', 'vertical'), 'tracked directions',
                           choices=('lateral', 'longitudinal', 'vertical'), min_items=1,
                           unique=True)
ATTEMPTS = ParameterSpec('max_attempts', 3, 'corrections at most', minimum=1)
ERROR_MM = ParameterSpec('setup_error_mm', (0.0, 0.0, 0.0), 'setup error', unit='mm',
                         min_items=3, max_items=3)
NOISE = ParameterSpec('noise_mm', 0.1, 'uncertainty', unit='mm', minimum=0.0)
OFFSET = ParameterSpec('offset_m', 0.0, 'any offset', unit='m')
BELOW = ParameterSpec('fraction', 0.5, 'a fraction', exclusive_minimum=0.0,
                      exclusive_maximum=1.0)
ANYTHING = ParameterSpec('anything', 0.0, 'not even finite', finite=False)
TOPICS = ParameterSpec('topics', ('/a',), 'topics', check=_absolute,
                       allowed='an absolute name', max_items=2)


def test_help_lists_every_parameter_with_type_unit_default_and_allowed_values() -> None:
    text = format_help(HELP)
    assert text.startswith('usage: couch_x [-h] [--ros-args')
    assert 'Does x well.' in text
    assert '  port (string; required)' in text
    # Wrapped: a parameter's line goes on, indented, below.
    assert ('  rate_hz (float; Hz; default 250.0; allowed: > 0 and <= 1000 Hz; can be changed at '
            'run\n    time)\n      publishing rate\n') in text
    assert max(len(line) for line in text.splitlines()[:-1]) <= 92
    assert '  topics (string list; default [a, b])' in text
    assert "  zones (string; default '[]')" in text
    assert 'Floats must be finite and take integers too' in text
    assert text.rstrip().endswith('couch_x --ros-args -p port:=loop://')


@pytest.mark.parametrize(('spec', 'words'), [
    (LAG, '>= 0 and <= 0.6 s'),
    (RATE, '> 0 and <= 1000 Hz'),
    (BELOW, '> 0 and < 1'),
    (ParameterSpec('age_s', 0.5, 'age', unit='s', exclusive_maximum=2.0), '< 2 s'),
    (ATTEMPTS, '>= 1'),
    (PREDICTOR, 'one of none, velocity, ridge, pattern, hold'),
    (DIRECTIONS, 'at least 1 value, no repeats, each one of lateral, longitudinal, vertical'),
    (ERROR_MM, '3 values'),
    (TOPICS, 'at most 2 values, each an absolute name'),
    (ParameterSpec('xs', (1, 2), 'xs', min_items=1, max_items=4, minimum=0), '1 to 4 values, each >= 0'),
    (OFFSET, ''),
    (SPECS[2], ''),
])
def test_the_allowed_words_are_written_from_the_constraints(spec: ParameterSpec,
                                                            words: str) -> None:
    assert spec.allowed_text == words
    text = ' '.join(format_help(NodeHelp('x', 'x', (spec,))).split())
    assert (f'allowed: {words})' in text or f'allowed: {words};' in text) is bool(words)


@pytest.mark.parametrize(('spec', 'value', 'cleaned'), [
    (RATE, 250, 250.0),
    (RATE, 1000.0, 1000.0),
    (LAG, 0, 0.0),
    (LAG, 0.6, 0.6),
    (ATTEMPTS, 1, 1),
    (PREDICTOR, 'hold', 'hold'),
    (DIRECTIONS, ['lateral', 'vertical'], ('lateral', 'vertical')),
    (ERROR_MM, [2, -1, 0], (2.0, -1.0, 0.0)),
    (ERROR_MM, array.array('q', [1, 2, 3]), (1.0, 2.0, 3.0)),
    (ERROR_MM, array.array('d', [0.5, 2, 3]), (0.5, 2.0, 3.0)),
    (ANYTHING, math.inf, math.inf),
    (OFFSET, -7.5, -7.5),
    (TOPICS, ['/x'], ('/x',)),
    (ParameterSpec('on', False, 'a switch'), True, True),
])
def test_allowed_values_are_returned_cleaned(spec: ParameterSpec, value: object,
                                             cleaned: object) -> None:
    result = check_value(spec, value)
    assert result == cleaned
    assert type(result) is type(cleaned)
    if isinstance(result, tuple):
        assert [type(v) for v in result] == [type(v) for v in cleaned]  # type: ignore[attr-defined]


def test_an_integer_for_a_float_is_converted_and_nothing_else_is() -> None:
    assert type(coerce_value(RATE, 0)) is float
    assert coerce_value(OFFSET, -1) == -1.0
    with pytest.raises(ParameterTypeError):
        coerce_value(RATE, True)  # a bool is an int to Python, not to a parameter
    with pytest.raises(ParameterTypeError):
        coerce_value(ATTEMPTS, 2.0)  # a float for an int is not converted


@pytest.mark.parametrize(('spec', 'value', 'message'), [
    (LAG, math.nan, 'parameter lag_s must be a finite number >= 0 and <= 0.6 s, got nan'),
    (LAG, -1.0, 'parameter lag_s must be >= 0 and <= 0.6 s, got -1.0'),
    (LAG, 0.61, 'parameter lag_s must be >= 0 and <= 0.6 s, got 0.61'),
    (RATE, 0, 'parameter publish_rate_hz must be > 0 and <= 1000 Hz, got 0.0'),
    (RATE, math.inf, 'parameter publish_rate_hz must be a finite number > 0 and <= 1000 Hz, got inf'),
    (BELOW, 1.0, 'parameter fraction must be > 0 and < 1, got 1.0'),
    (BELOW, 0.0, 'parameter fraction must be > 0 and < 1, got 0.0'),
    (OFFSET, -math.inf, 'parameter offset_m must be a finite number, got -inf'),
    (NOISE, math.nan, 'parameter noise_mm must be a finite number >= 0 mm, got nan'),
    (ATTEMPTS, 0, 'parameter max_attempts must be >= 1, got 0'),
    (PREDICTOR, 'nope', "parameter predictor must be one of none, velocity, ridge, pattern, hold, "
                        "got 'nope'"),
    (DIRECTIONS, ['banana'], "parameter directions[0] must be one of lateral, longitudinal, "
                             "vertical, got 'banana'"),
    (DIRECTIONS, ['vertical', 'up'], "parameter directions[1] must be one of lateral, "
                                     "longitudinal, vertical, got 'up'"),
    (DIRECTIONS, ['lateral', 'lateral'], "parameter directions must have at least 1 value, no "
                                         "repeats, got ['lateral', 'lateral']"),
    (DIRECTIONS, [], 'parameter directions must have at least 1 value, no repeats, got []'),
    (ERROR_MM, [1.0, 2.0], 'parameter setup_error_mm must have 3 values, got [1.0, 2.0]'),
    (ERROR_MM, [1.0, math.nan, 2.0], 'parameter setup_error_mm[1] must be a finite number, got nan'),
    (TOPICS, ['/a', 'b'], "parameter topics[1] must be an absolute name (relative), got 'b'"),
    (TOPICS, ['/a', '/b', '/c'], 'parameter topics must have at most 2 values'),
])
def test_a_value_outside_the_constraints_is_refused_with_name_rule_and_value(
        spec: ParameterSpec, value: object, message: str) -> None:
    with pytest.raises(ParameterValueError) as raised:
        check_value(spec, value)
    assert str(raised.value).startswith(message)


@pytest.mark.parametrize(('spec', 'value', 'message'), [
    (ParameterSpec('split_duration_s', 0.9, 'split', unit='s'), True,
     'parameter split_duration_s must be a float (s), got bool True'),
    (RATE, 'fast', "parameter publish_rate_hz must be a float (Hz), got string 'fast'"),
    (ATTEMPTS, 1.5, 'parameter max_attempts must be an int, got float 1.5'),
    (PREDICTOR, 3, 'parameter predictor must be a string, got integer 3'),
    (DIRECTIONS, 'lateral', "parameter directions must be a string list, got string 'lateral'"),
    (DIRECTIONS, [1, 2], 'parameter directions must be a string list, got integer list [1, 2]'),
    (ERROR_MM, 1.0, 'parameter setup_error_mm must be a float list (mm), got float 1.0'),
    (ParameterSpec('on', False, 'a switch'), 1, 'parameter on must be a bool, got integer 1'),
])
def test_a_value_of_another_type_is_refused_with_both_types(spec: ParameterSpec, value: object,
                                                            message: str) -> None:
    with pytest.raises(ParameterTypeError) as raised:
        check_value(spec, value)
    assert str(raised.value) == message


@pytest.mark.parametrize(('kwargs', 'message'), [
    ({'default': 1.0, 'minimum': 0.0, 'exclusive_minimum': 0.0},
     'give minimum or exclusive_minimum, not both'),
    ({'default': 1.0, 'maximum': 2.0, 'exclusive_maximum': 2.0},
     'give maximum or exclusive_maximum, not both'),
    ({'default': 'a', 'minimum': 0.0}, 'bounds need numbers, not string values'),
    ({'default': True, 'maximum': 1}, 'bounds need numbers, not bool values'),
    ({'default': True, 'choices': (True,)}, 'choices need strings or integers, not bool values'),
    ({'default': 'a', 'choices': ('a', 1)}, r"choices \('a', 1\) must be strings"),
    ({'default': 1, 'choices': (1, 2), 'minimum': 0}, 'give choices or bounds, not both'),
    ({'default': 1.0, 'unique': True}, 'min_items, max_items and unique are for lists'),
    ({'default': 1.0, 'min_items': 1}, 'min_items, max_items and unique are for lists'),
    ({'default': 'a', 'check': _absolute}, 'a check needs its allowed words'),
    ({'default': 'a', 'allowed': 'anything'}, 'allowed words need their check'),
    ({'default': -1.0, 'minimum': 0.0},
     r'the default breaks the constraints \(parameter x must be >= 0, got -1.0\)'),
    ({'default': math.nan}, 'the default breaks the constraints'),
    ({'default': 'up', 'choices': ('down',)}, 'the default breaks the constraints'),
    ({'default': 1.0, 'tightens': 'down'},
     'tightens is for a parameter that can be changed at run time'),
    ({'default': 1.0, 'read_only': False, 'tightens': 'lower'},
     "tightens must be 'down', 'up' or '', not 'lower'"),
    ({'default': 'a', 'read_only': False, 'tightens': 'up'},
     'tightens needs a number, not string values'),
    ({'default': True, 'read_only': False, 'tightens': 'up'},
     'tightens needs a number, not bool values'),
    ({'default': (1.0,), 'read_only': False, 'tightens': 'down'},
     'tightens needs a number, not float list values'),
])
def test_constraints_that_cannot_hold_are_refused_when_the_spec_is_made(
        kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=f'parameter x: .*{message}'):
        ParameterSpec('x', description='x', **kwargs)  # type: ignore[arg-type]


#: Safety bounds that may only be tightened at run time.
MAX_AGE = ParameterSpec('max_command_age_s', 0.5, 'oldest command', unit='s',
                        exclusive_minimum=0.0, read_only=False, tightens='down')
MIN_ATTEMPTS = ParameterSpec('min_attempts', 2, 'attempts at least', minimum=1,
                             read_only=False, tightens='up')


def test_the_help_and_the_spec_say_which_way_a_safety_bound_may_move() -> None:
    assert MAX_AGE.run_time_text == 'can be changed at run time, only lowered'
    assert MIN_ATTEMPTS.run_time_text == 'can be changed at run time, only raised'
    assert SPECS[1].run_time_text == 'can be changed at run time'
    assert SPECS[0].run_time_text == ''
    text = format_help(NodeHelp('couch_x', 'x', (MAX_AGE, MIN_ATTEMPTS)))
    assert ('  max_command_age_s (float; s; default 0.5; allowed: > 0 s; can be changed at run '
            'time, only\n    lowered)\n') in text
    assert ('  min_attempts (int; default 2; allowed: >= 1; can be changed at run time, only '
            'raised)\n') in text
    assert 'or one that loosens a safety bound marked "only lowered" or "only raised"' in ' '.join(
        text.split())


@pytest.mark.parametrize(('spec', 'now', 'asked'), [
    (MAX_AGE, 0.5, 0.5), (MAX_AGE, 0.5, 0.3), (MAX_AGE, 0.5, 1e-9),
    (MIN_ATTEMPTS, 2, 2), (MIN_ATTEMPTS, 2, 5),
    (SPECS[1], 250.0, 1000.0), (SPECS[1], 250.0, 1.0),  # not a safety bound: either way
])
def test_a_safety_bound_may_be_tightened_or_kept(spec: ParameterSpec, now: object,
                                                 asked: object) -> None:
    check_tightening(spec, now, asked, 'couch_x')


@pytest.mark.parametrize(('spec', 'now', 'asked', 'message'), [
    (MAX_AGE, 0.5, 1e9, 'parameter max_command_age_s is a safety bound: at run time it may only '
     'be lowered (now 0.5 s, asked 1e+09 s); restart couch_plant with --ros-args -p '
     'max_command_age_s:=1e+09 to loosen it'),
    (MAX_AGE, 0.3, 0.4, 'parameter max_command_age_s is a safety bound: at run time it may only '
     'be lowered (now 0.3 s, asked 0.4 s); restart couch_plant with --ros-args -p '
     'max_command_age_s:=0.4 to loosen it'),
    (MIN_ATTEMPTS, 2, 1, 'parameter min_attempts is a safety bound: at run time it may only be '
     'raised (now 2, asked 1); restart couch_plant with --ros-args -p min_attempts:=1 to '
     'loosen it'),
])
def test_a_safety_bound_loosened_is_refused_with_both_values_and_the_restart(
        spec: ParameterSpec, now: object, asked: object, message: str) -> None:
    with pytest.raises(ParameterValueError) as raised:
        check_tightening(spec, now, asked, 'couch_plant')
    assert str(raised.value) == message


def test_the_empty_default_of_a_required_parameter_need_not_satisfy_the_constraints() -> None:
    spec = ParameterSpec('bag', '', 'bag', required=True, check=_absolute, allowed='absolute')
    assert check_value(spec, '/bags/x') == '/bags/x'
    with pytest.raises(ParameterValueError, match="parameter bag must be absolute"):
        check_value(spec, '')


def test_list_defaults_are_stored_as_tuples_and_declared_as_lists() -> None:
    assert SPECS[2].default == ('a', 'b')
    assert SPECS[2].ros_default == ['a', 'b']
    assert SPECS[1].describe() == 'publishing rate, Hz'
    assert SPECS[1].type_phrase == 'a float (Hz)'
    assert ATTEMPTS.type_phrase == 'an int'


def test_an_empty_list_default_is_refused() -> None:
    with pytest.raises(ValueError, match='parameter topics: a list default needs an element'):
        ParameterSpec('topics', (), 'topics')


def test_an_unsupported_default_is_refused() -> None:
    with pytest.raises(TypeError, match='unsupported parameter value None'):
        ParameterSpec('x', None, 'nothing')  # type: ignore[arg-type]


def test_a_parameter_declared_twice_is_refused() -> None:
    with pytest.raises(ValueError, match='couch_x: parameters declared twice: port'):
        NodeHelp('couch_x', 'x', (SPECS[0], SPECS[0]))


@pytest.mark.parametrize(('value', 'text'), [
    (True, 'true'), (3, '3'), (2.0, '2.0'), (1e-4, '0.0001'), ('hexapod', 'hexapod'),
    ('', "''"), ('1.5', "'1.5'"), ('true', "'true'"), (('x', 'y'), '[x, y]'),
    ((1.0, 2.5), '[1.0, 2.5]'),
])
def test_values_are_written_as_after_name_colon_equals(value: object, text: str) -> None:
    assert format_value(value) == text  # type: ignore[arg-type]


@pytest.mark.parametrize(('argv', 'wanted'), [
    (['--help'], True), (['-h'], True), (['--ros-args', '--help'], True),
    (['--ros-args', '-p', 'model:=pps', '-h'], True), ([], False),
    (['--ros-args', '-p', 'help:=1'], False),
])
def test_wants_help(argv: list[str], wanted: bool) -> None:
    assert wants_help(argv) is wanted
