"""couch_interfaces.params: parameter specs and the help text, without ROS."""

from __future__ import annotations

import pytest

from couch_interfaces.params import NodeHelp, ParameterSpec, format_help, format_value, wants_help

SPECS = (
    ParameterSpec('port', '', 'serial port', required=True, example='/dev/ttyUSB0'),
    ParameterSpec('rate_hz', 250.0, 'publishing rate', unit='Hz', allowed='0 < rate <= 1000',
                  read_only=False),
    ParameterSpec('topics', ['a', 'b'], 'topics'),
    ParameterSpec('zones', '[]', 'a YAML list in a string'),
)
HELP = NodeHelp('couch_x', 'Does   x\nwell.', SPECS, 'couch_x --ros-args -p port:=loop://')


def test_help_lists_every_parameter_with_type_unit_default_and_allowed_values() -> None:
    text = format_help(HELP)
    assert text.startswith('usage: couch_x [-h] [--ros-args')
    assert 'Does x well.' in text
    assert '  port (string; required)' in text
    assert ('  rate_hz (float; Hz; default 250.0; allowed: 0 < rate <= 1000; can be changed '
            'at run time)') in text
    assert '  topics (string list; default [a, b])' in text
    assert "  zones (string; default '[]')" in text
    assert text.rstrip().endswith('couch_x --ros-args -p port:=loop://')


def test_list_defaults_are_stored_as_tuples_and_declared_as_lists() -> None:
    assert SPECS[2].default == ('a', 'b')
    assert SPECS[2].ros_default == ['a', 'b']
    assert SPECS[1].describe() == 'publishing rate, Hz'


def test_an_empty_list_default_is_refused() -> None:
    with pytest.raises(ValueError, match='parameter topics: a list default needs an element'):
        ParameterSpec('topics', (), 'topics')


def test_an_unsupported_default_is_refused() -> None:
    with pytest.raises(TypeError, match='unsupported parameter value None'):
        _ = ParameterSpec('x', None, 'nothing').type_name  # type: ignore[arg-type]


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

