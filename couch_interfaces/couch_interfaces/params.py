"""Node parameters as data: the one table a node declares from, checks against and its
``--help`` prints.

Plain Python (no rclpy). Each node module holds a tuple of :class:`ParameterSpec` and a
:class:`NodeHelp`; ``couch_interfaces.node_support.declare_parameters`` declares the
parameters from the specs and checks every value with :func:`check_value` (at start and on
every change at run time), and ``run_node`` prints :func:`format_help` for ``-h`` /
``--help`` (also after ``--ros-args``) before ``rclpy.init``. The allowed values in the help
are written from the same constraints that the check applies, so the two cannot drift
apart, and neither can the help drift from what the node declares.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from couch_interfaces.errors import ParameterTypeError, ParameterValueError

#: What a ROS parameter of the suite can hold (lists are stored as tuples).
ParameterValue = bool | int | float | str | tuple[bool, ...] | tuple[int, ...] | \
    tuple[float, ...] | tuple[str, ...]

#: A constraint that bounds and choices cannot say: what is wrong with a value (a few
#: words), or None when it is fine. For a list it is asked about each element.
Check = Callable[[Any], str | None]

#: Which way a safety bound may move at run time: ``'down'`` (only lowered), ``'up'`` (only
#: raised), ``''`` (either way, or not a safety bound).
Tightens = Literal['down', 'up', '']
_TIGHTEN_WORDS = {'down': 'lowered', 'up': 'raised'}

#: The command-line flags that ask for the help, before or after ``--ros-args``.
HELP_FLAGS = ('-h', '--help')

_WIDTH = 92
_YAML_WORDS = ('true', 'false', 'yes', 'no', 'on', 'off', 'null', '~')


@dataclass(frozen=True)
class ParameterSpec:
    """One ROS parameter of a node, with what it allows.

    The constraints apply to the value, or to each element of a list. A float must be
    finite unless ``finite=False``; an integer is accepted for a float (and converted).

    Args:
        name: the parameter name.
        default: its default; its type is the parameter's type (a list's element type
            counts, so a list default needs at least one element). It must satisfy the
            constraints, unless the parameter is required.
        description: what it sets, without the unit.
        unit: the unit of a number (``Hz``, ``s``, ``m``), empty for none.
        read_only: whether the node reads it only at start (most do); if not, the node
            applies a change at run time.
        tightens: for a number that can be changed at run time and is a safety bound, the
            way it may move at run time: ``'down'`` (only lowered, as a maximum age) or
            ``'up'`` (only raised); a change the other way (loosening it) is refused, and
            needs a restart. Empty: either way.
        required: the node refuses to start while it has its (empty) default.
        example: a value to show in the message about a missing required parameter.
        minimum: the smallest allowed number.
        exclusive_minimum: every allowed number is larger than this (instead of ``minimum``).
        maximum: the largest allowed number.
        exclusive_maximum: every allowed number is smaller than this (instead of ``maximum``).
        choices: the allowed values of a string or integer.
        finite: a float must be finite (no NaN, no infinity).
        min_items: a list has at least this many elements.
        max_items: a list has at most this many elements.
        unique: a list holds no element twice.
        check: the rare rest (see :data:`Check`); needs ``allowed``.
        allowed: the words for ``check`` in the help and in the message; only with it.
    """

    name: str
    default: ParameterValue
    description: str
    unit: str = ''
    read_only: bool = True
    tightens: Tightens = ''
    required: bool = False
    example: str = ''
    minimum: float | None = None
    exclusive_minimum: float | None = None
    maximum: float | None = None
    exclusive_maximum: float | None = None
    choices: tuple[str | int, ...] = ()
    finite: bool = True
    min_items: int = 0
    max_items: int | None = None
    unique: bool = False
    check: Check | None = None
    allowed: str = ''

    def __post_init__(self) -> None:
        if isinstance(self.default, list):
            object.__setattr__(self, 'default', tuple(self.default))
        if isinstance(self.default, tuple) and not self.default:
            msg = f'parameter {self.name}: a list default needs an element to give its type'
            raise ValueError(msg)
        if isinstance(self.choices, list):
            object.__setattr__(self, 'choices', tuple(self.choices))
        _ = self.type_name  # TypeError for a type a parameter cannot have
        problem = self._spec_problem()
        if problem:
            raise ValueError(f'parameter {self.name}: {problem}')
        if not self.required:
            try:
                check_value(self, self.default)
            except (ParameterTypeError, ParameterValueError) as err:
                msg = f'parameter {self.name}: the default breaks the constraints ({err})'
                raise ValueError(msg) from err

    def _spec_problem(self) -> str:
        """What makes the constraints unusable for the parameter's type, '' if nothing."""
        element = self.element_type
        is_list = isinstance(self.default, tuple)
        if self.minimum is not None and self.exclusive_minimum is not None:
            return 'give minimum or exclusive_minimum, not both'
        if self.maximum is not None and self.exclusive_maximum is not None:
            return 'give maximum or exclusive_maximum, not both'
        if self._bounds() != (None, None) and element not in (int, float):
            return f'bounds need numbers, not {self.type_name} values'
        if self.choices:
            if self._bounds() != (None, None):
                return 'give choices or bounds, not both'
            if element not in (int, str):
                return f'choices need strings or integers, not {self.type_name} values'
            if any(type(c) is not element for c in self.choices):
                return f'choices {self.choices!r} must be {_scalar_type_name(self.default_element)}s'
        if not is_list and (self.min_items or self.max_items is not None or self.unique):
            return 'min_items, max_items and unique are for lists'
        if (self.check is None) != (not self.allowed):
            return 'a check needs its allowed words, and allowed words need their check'
        if self.tightens:
            if self.tightens not in _TIGHTEN_WORDS:
                return f"tightens must be 'down', 'up' or '', not {self.tightens!r}"
            if self.read_only:
                return 'tightens is for a parameter that can be changed at run time'
            if is_list or element not in (int, float):
                return f'tightens needs a number, not {self.type_name} values'
        return ''

    @property
    def default_element(self) -> bool | int | float | str:
        """The default, or a list default's first element."""
        return self.default[0] if isinstance(self.default, tuple) else self.default

    @property
    def element_type(self) -> type:
        """The Python type of the value, or of a list's elements."""
        return type(self.default_element)

    @property
    def type_name(self) -> str:
        """``bool``, ``int``, ``float``, ``string`` or ``<element> list``."""
        if isinstance(self.default, tuple):
            return f'{_scalar_type_name(self.default[0])} list'
        return _scalar_type_name(self.default)

    @property
    def type_phrase(self) -> str:
        """``a float (Hz)``, ``an int``, ``a string list``: what the value must be."""
        article = 'an' if self.type_name[0] in 'aeiou' else 'a'
        return f'{article} {self.type_name}' + (f' ({self.unit})' if self.unit else '')

    @property
    def ros_default(self) -> bool | int | float | str | list[Any]:
        """The default as ``declare_parameter`` takes it (lists as lists)."""
        return list(self.default) if isinstance(self.default, tuple) else self.default

    @property
    def run_time_text(self) -> str:
        """``can be changed at run time`` (with ``, only lowered`` or ``, only raised`` for a
        safety bound), '' for a parameter read only at start."""
        if self.read_only:
            return ''
        if self.tightens:
            return f'can be changed at run time, only {_TIGHTEN_WORDS[self.tightens]}'
        return 'can be changed at run time'

    def describe(self) -> str:
        """The description with its unit, for the ROS parameter descriptor."""
        return f'{self.description}, {self.unit}' if self.unit else self.description

    def _bounds(self) -> tuple[str | None, str | None]:
        """The lower and upper bound in words (``> 0``, ``<= 1000``), None where unbounded."""
        low = high = None
        if self.minimum is not None:
            low = f'>= {_number(self.minimum)}'
        elif self.exclusive_minimum is not None:
            low = f'> {_number(self.exclusive_minimum)}'
        if self.maximum is not None:
            high = f'<= {_number(self.maximum)}'
        elif self.exclusive_maximum is not None:
            high = f'< {_number(self.exclusive_maximum)}'
        return low, high

    def element_rule(self) -> str:
        """What one value (or one element of a list) must be, in words with the unit:
        ``> 0 and <= 1000 Hz``, ``one of tilt_roll, hexapod, pps``; '' for anything."""
        words = [w for w in self._bounds() if w]
        rule = ' and '.join(words)
        if rule and self.unit:
            rule += f' {self.unit}'
        if self.choices:
            rule = 'one of ' + ', '.join(str(c) for c in self.choices)
        if self.allowed:
            rule = f'{rule}, {self.allowed}' if rule else self.allowed
        return rule

    def list_rule(self) -> str:
        """What a list must be as a whole (``3 values, no repeats``); '' for anything."""
        low, high = self.min_items, self.max_items
        words = []
        if high is not None and low == high:
            words.append(f'{low} value{"s" if low != 1 else ""}')
        elif high is not None and low:
            words.append(f'{low} to {high} values')
        elif high is not None:
            words.append(f'at most {high} value{"s" if high != 1 else ""}')
        elif low:
            words.append(f'at least {low} value{"s" if low != 1 else ""}')
        if self.unique:
            words.append('no repeats')
        return ', '.join(words)

    @property
    def allowed_text(self) -> str:
        """The allowed values in words, as the help prints them; '' for any value."""
        element = self.element_rule()
        if not isinstance(self.default, tuple):
            return element
        parts = [self.list_rule(), f'each {element}' if element else '']
        return ', '.join(p for p in parts if p)


def _number(value: float) -> str:
    return f'{value:g}'


def _scalar_type_name(value: object) -> str:
    if isinstance(value, bool):
        return 'bool'
    if isinstance(value, int):
        return 'int'
    if isinstance(value, float):
        return 'float'
    if isinstance(value, str):
        return 'string'
    msg = f'unsupported parameter value {value!r} of type {type(value).__name__}'
    raise TypeError(msg)


def _given_kind(value: object) -> str:
    """What a given value is, in words (``integer``, ``bool``, ``float list``)."""
    if isinstance(value, str):
        return 'string'
    if isinstance(value, bool):
        return 'bool'
    if isinstance(value, int):
        return 'integer'
    if isinstance(value, float):
        return 'float'
    if hasattr(value, '__iter__'):
        items = list(value)
        return f'{_given_kind(items[0])} list' if items else 'empty list'
    return type(value).__name__


def _shown(value: object) -> str:
    """A given value in a message: repr, lists with their elements' reprs."""
    if not isinstance(value, str | bytes) and hasattr(value, '__iter__'):
        return '[' + ', '.join(_shown(v) for v in value) + ']'
    return repr(value)


def _coerce_scalar(element: type, value: object) -> bool | int | float | str | None:
    """``value`` as a value of type ``element`` (an int as a float), None if it is not one."""
    if element is float and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if element is int and isinstance(value, int) and not isinstance(value, bool):
        return int(value)
    if element is bool and isinstance(value, bool):
        return value
    if element is str and isinstance(value, str):
        return value
    return None


def coerce_value(spec: ParameterSpec, value: object) -> ParameterValue:
    """``value`` in the type of ``spec``'s default: an int (or int list) as a float (list)
    where floats are declared, a list as a tuple.

    Raises:
        ParameterTypeError: the value is of another type (a bool or a string where a number
            is expected, a scalar for a list, ...).
    """
    element = spec.element_type
    if isinstance(spec.default, tuple):
        if not isinstance(value, str | bytes) and hasattr(value, '__iter__'):
            items = [_coerce_scalar(element, v) for v in value]
            if all(item is not None for item in items):
                return tuple(items)  # type: ignore[return-value]  # no None left: checked above
    else:
        scalar = _coerce_scalar(element, value)
        if scalar is not None:
            return scalar
    msg = f'parameter {spec.name} must be {spec.type_phrase}, got {_given_kind(value)} {_shown(value)}'
    raise ParameterTypeError(msg)


def _within(spec: ParameterSpec, value: bool | int | float | str) -> bool:
    """Whether one value (or element) is within ``spec``'s bounds and among its choices."""
    if isinstance(value, int | float) and not isinstance(value, bool):
        if spec.minimum is not None and not value >= spec.minimum:
            return False
        if spec.exclusive_minimum is not None and not value > spec.exclusive_minimum:
            return False
        if spec.maximum is not None and not value <= spec.maximum:
            return False
        if spec.exclusive_maximum is not None and not value < spec.exclusive_maximum:
            return False
    return not spec.choices or value in spec.choices


def check_value(spec: ParameterSpec, value: object) -> ParameterValue:
    """Return ``value`` cleaned (see :func:`coerce_value`) once it satisfies ``spec``.

    Raises:
        ParameterTypeError: the value is of another type.
        ParameterValueError: it breaks a constraint; the message names the parameter (and the
            element of a list), what is allowed and what was given.
    """
    cleaned = coerce_value(spec, value)
    if isinstance(cleaned, tuple):
        elements: list[tuple[str, Any]] = [
            (f'{spec.name}[{i}]', v) for i, v in enumerate(cleaned)]
        rule = spec.list_rule()
        count = len(cleaned)
        too_few = count < spec.min_items
        too_many = spec.max_items is not None and count > spec.max_items
        repeated = spec.unique and len(set(cleaned)) != count
        if too_few or too_many or repeated:
            msg = f'parameter {spec.name} must have {rule}, got {_shown(cleaned)}'
            raise ParameterValueError(msg)
    else:
        elements = [(spec.name, cleaned)]
    for name, element in elements:
        rule = spec.element_rule()
        if isinstance(element, float) and spec.finite and not math.isfinite(element):
            rule = f'a finite number {rule}' if rule else 'a finite number'
        elif _within(spec, element):
            problem = spec.check(element) if spec.check is not None else None
            if not problem:
                continue
            rule = f'{rule} ({problem})'
        msg = f'parameter {name} must be {rule}, got {_shown(element)}'
        raise ParameterValueError(msg)
    return cleaned


def check_tightening(spec: ParameterSpec, current: float, value: float,
                     node_name: str) -> None:
    """Refuse a run-time change of a safety bound that loosens it (see
    ``ParameterSpec.tightens``): ``value`` (one :func:`check_value` allows) against the
    parameter's ``current`` value. The same value, or one that tightens it, passes; so does
    any value of a parameter that is not a safety bound.

    Raises:
        ParameterValueError: it loosens the bound; the message says which way it may move,
            both values, and the restart that loosens it.
    """
    if not spec.tightens:
        return
    if value > current if spec.tightens == 'down' else value < current:
        unit = f' {spec.unit}' if spec.unit else ''
        msg = (f'parameter {spec.name} is a safety bound: at run time it may only be '
               f'{_TIGHTEN_WORDS[spec.tightens]} (now {_number(current)}{unit}, asked '
               f'{_number(value)}{unit}); restart {node_name} with --ros-args -p '
               f'{spec.name}:={format_value(value)} to loosen it')
        raise ParameterValueError(msg)


def format_value(value: ParameterValue) -> str:
    """A value as it is written after ``-p name:=`` (floats always with a point)."""
    if isinstance(value, tuple):
        return '[' + ', '.join(format_value(v) for v in value) + ']'
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        text = f'{value:.6g}'
        if math.isfinite(value) and not any(c in text for c in '.e'):
            text += '.0'
        return text
    if isinstance(value, str):
        # Quoted where ROS would read it as something else than a string.
        return value if value and not _looks_typed(value) else repr(value)
    return str(value)


def _looks_typed(text: str) -> bool:
    """Whether rcl's YAML reading of ``text`` would not give a string."""
    if text[0] in '[{\'"' or text.lower() in _YAML_WORDS:
        return True
    try:
        float(text)
    except ValueError:
        return False
    return True


@dataclass(frozen=True)
class NodeHelp:
    """What ``<executable> --help`` prints for a node.

    Args:
        executable: the console script's name.
        summary: what the node does, one paragraph (re-wrapped).
        parameters: the node's parameters, in declaration order.
        example: one example command line.
    """

    executable: str
    summary: str
    parameters: tuple[ParameterSpec, ...] = field(default_factory=tuple)
    example: str = ''

    def __post_init__(self) -> None:
        names = [p.name for p in self.parameters]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            msg = f'{self.executable}: parameters declared twice: {", ".join(duplicates)}'
            raise ValueError(msg)

    def spec(self, name: str) -> ParameterSpec:
        """The spec of parameter ``name`` (KeyError if the node has none)."""
        for parameter in self.parameters:
            if parameter.name == name:
                return parameter
        raise KeyError(name)


def _parameter_lines(spec: ParameterSpec) -> list[str]:
    facts = [spec.type_name]
    if spec.unit:
        facts.append(spec.unit)
    facts.append('required' if spec.required else f'default {format_value(spec.default)}')
    if spec.allowed_text:
        facts.append(f'allowed: {spec.allowed_text}')
    if spec.run_time_text:
        facts.append(spec.run_time_text)
    head = textwrap.wrap(f'{spec.name} ({"; ".join(facts)})', _WIDTH, initial_indent='  ',
                         subsequent_indent=' ' * 4, break_on_hyphens=False)
    body = textwrap.wrap(spec.description, _WIDTH, initial_indent=' ' * 6,
                         subsequent_indent=' ' * 6)
    return [*head, *body]


#: Under the parameters' heading of the help: how values are checked.
_VALIDATION_NOTE = (
    'Floats must be finite and take integers too (250 for 250.0). A value the node cannot '
    'use stops it at start with one line and exit status 2; at run time (ros2 param set) '
    'the node refuses it with the reason, and refuses a change to a parameter it reads only '
    'at start, or one that loosens a safety bound marked "only lowered" or "only raised".')


def format_help(node_help: NodeHelp) -> str:
    """The text of ``<executable> --help``: usage, summary, parameters, example."""
    exe = node_help.executable
    lines = [f'usage: {exe} [-h] [--ros-args [-p NAME:=VALUE ...] [--params-file FILE] ...]',
             '']
    lines += textwrap.wrap(' '.join(node_help.summary.split()), _WIDTH)
    lines += ['', 'ROS parameters (--ros-args -p NAME:=VALUE, or a --params-file with a '
              f'section {exe}:):']
    if node_help.parameters:
        lines += textwrap.wrap(_VALIDATION_NOTE, _WIDTH, initial_indent='  ',
                               subsequent_indent='  ')
        lines.append('')
        for spec in node_help.parameters:
            lines += _parameter_lines(spec)
    else:
        lines.append('  (none)')
    lines += ['', 'options:',
              '  -h, --help            show this help and exit (also after --ros-args)']
    if node_help.example:
        lines += ['', 'example:', f'  {node_help.example}']
    return '\n'.join(lines) + '\n'


def wants_help(argv: Sequence[str]) -> bool:
    """Whether the command line (without the program name) asks for the help.

    ``-h`` and ``--help`` count anywhere, also inside a ``--ros-args`` section, where rcl
    would otherwise refuse them as unknown ROS arguments.
    """
    return any(arg in HELP_FLAGS for arg in argv)
