"""Node parameters as data: the one table a node declares from and its ``--help`` prints.

Plain Python (no rclpy). Each node module holds a tuple of :class:`ParameterSpec` and a
:class:`NodeHelp`; ``couch_interfaces.node_support.declare_parameters`` declares the
parameters from the specs, and ``run_node`` prints :func:`format_help` for ``-h`` /
``--help`` (also after ``--ros-args``) before ``rclpy.init``, so the help cannot drift
from what the node declares.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass, field

#: What a ROS parameter of the suite can hold (lists are stored as tuples).
ParameterValue = bool | int | float | str | tuple[bool, ...] | tuple[int, ...] | \
    tuple[float, ...] | tuple[str, ...]

#: The command-line flags that ask for the help, before or after ``--ros-args``.
HELP_FLAGS = ('-h', '--help')

_WIDTH = 92
_YAML_WORDS = ('true', 'false', 'yes', 'no', 'on', 'off', 'null', '~')


@dataclass(frozen=True)
class ParameterSpec:
    """One ROS parameter of a node.

    Args:
        name: the parameter name.
        default: its default; its type is the parameter's type (a list's element type
            counts, so a list default needs at least one element).
        description: what it sets, without the unit.
        unit: the unit of a number (``Hz``, ``s``, ``m``), empty for none.
        allowed: the allowed values in words (``tilt_roll, hexapod or pps``, ``> 0``).
        read_only: whether it is fixed once the node runs (most are).
        required: the node refuses to start while it has its (empty) default.
        example: a value to show in the message about a missing required parameter.
    """

    name: str
    default: ParameterValue
    description: str
    unit: str = ''
    allowed: str = ''
    read_only: bool = True
    required: bool = False
    example: str = ''

    def __post_init__(self) -> None:
        if isinstance(self.default, list):
            object.__setattr__(self, 'default', tuple(self.default))
        if isinstance(self.default, tuple) and not self.default:
            msg = f'parameter {self.name}: a list default needs an element to give its type'
            raise ValueError(msg)

    @property
    def type_name(self) -> str:
        """``bool``, ``int``, ``float``, ``string`` or ``<element> list``."""
        if isinstance(self.default, tuple):
            return f'{_scalar_type_name(self.default[0])} list'
        return _scalar_type_name(self.default)

    @property
    def ros_default(self) -> bool | int | float | str | list:
        """The default as ``declare_parameter`` takes it (lists as lists)."""
        return list(self.default) if isinstance(self.default, tuple) else self.default

    def describe(self) -> str:
        """The description with its unit, for the ROS parameter descriptor."""
        return f'{self.description}, {self.unit}' if self.unit else self.description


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
    if spec.allowed:
        facts.append(f'allowed: {spec.allowed}')
    if not spec.read_only:
        facts.append('can be changed at run time')
    head = f'  {spec.name} ({"; ".join(facts)})'
    body = textwrap.wrap(spec.description, _WIDTH, initial_indent=' ' * 6,
                         subsequent_indent=' ' * 6)
    return [head, *body]


def format_help(node_help: NodeHelp) -> str:
    """The text of ``<executable> --help``: usage, summary, parameters, example."""
    exe = node_help.executable
    lines = [f'usage: {exe} [-h] [--ros-args [-p NAME:=VALUE ...] [--params-file FILE] ...]',
             '']
    lines += textwrap.wrap(' '.join(node_help.summary.split()), _WIDTH)
    lines += ['', 'ROS parameters (--ros-args -p NAME:=VALUE, or a --params-file with a '
              f'section {exe}:):']
    if node_help.parameters:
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
