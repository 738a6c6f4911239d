"""Studies: a grid of tracking settings over folders of traces, with references and
cross-validation (``couch_study``).

A study file (YAML) names the traces, the settings and what to report::

    traces:                       # folders or files, relative to the study file
      - {path: ../data/traces/kim, format: kim, glob: 'LiverTraj_*.txt'}
    defaults:                     # optional: fields every setting starts from
      directions: [lateral, longitudinal, vertical]
    settings:
      hold_latency_0.2: {predict: false, latency_s: 0.2}
      pattern:                    # a grid: one setting per combination of the lists
        predictor: pattern
        grid: {latency_s: [0, 0.2], predictor_options.neighbours: [10, 30]}
    references: [oracle, ideal]   # optional (the default): per trace and directions
    targets: {pattern: 0.8}       # optional: setting (or grid) → minimum median reduction
    cross_validation:             # optional: tuned families, scored leave-one-trace-out
      pattern: {tune: [predictor_options.neighbours], per_latency: false}
      # or, choosing only among candidates never more than `margin` (a fraction) below
      # another setting's reduction on any training trace, at its condition:
      #   adaptive: {tune: [guard_memory_s], never_worse_than: hold, margin: 0.01}

A setting's keys are the fields of :class:`TrackingSetting` (but ``model``); a grid
expands into settings named ``pattern[latency_s=0.2,neighbours=10]``. Everything is checked
when the file is loaded (:func:`load_study`), the predictors through
``couch_controller.prediction.make_predictor``; a problem raises :class:`StudyError` naming
the file and the key.

A run (:func:`run_study`) splits the work into tasks of one trace and several settings,
each one ``evaluate_many`` (one batch of plants: cheaper than one setting at a time),
longest first, on an :class:`Executor` (in this process, local processes, or a Dask
cluster). Its rows (one per trace × setting and reference) do not depend on which executor
ran them, nor on how the settings were split into tasks, but for ``real_time_factor`` (a
timing). :func:`summarize` turns the rows into medians, per-trace tables, the references'
medians and the cross-validation (:func:`leave_one_trace_out`, a pure function of a
table of reductions).

No ROS; the only clock read is the run's wall time, reported as such.
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import json
import math
import os
import statistics
import time
import types
import typing
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import yaml

from couch_controller.prediction import predictor_name
from couch_controller.tracking import AXES, direction_axes
from couch_sim.bags.traces import FORMATS, Trace, load_trace, load_trace_bag
from couch_sim.errors import SimError, StudyError
from couch_sim.evaluation.evaluate import CONTROL_PERIOD_S, TrackingSetting, evaluate_many
from couch_sim.evaluation.references import (
    ORACLE_LEAD_FRACTION,
    OraclePredictor,
    cartesian_limits,
    ideal_couch,
)
from couch_sim.plant.parameters import PlantParameters, default_parameters

TraceKind = Literal['kim', 'extmarker', 'csv', 'bag']
TRACE_KINDS: tuple[TraceKind, ...] = (*FORMATS, 'bag')
#: A folder's files taken when a trace source gives no glob.
DEFAULT_GLOBS: dict[TraceKind, str] = {'kim': '*.txt', 'extmarker': '*.csv', 'csv': '*.csv',
                                       'bag': '*'}
Reference = Literal['oracle', 'ideal']
REFERENCES: tuple[Reference, ...] = ('oracle', 'ideal')
RowKind = Literal['setting', 'oracle', 'ideal']

TOP_KEYS = ('traces', 'defaults', 'settings', 'references', 'targets', 'cross_validation',
            'plant_params', 'control_period_s')
TRACE_KEYS = ('path', 'format', 'glob')
CV_KEYS = ('tune', 'per_latency', 'never_worse_than', 'margin')
#: The TrackingSetting fields a study file may set (all but the predictor instance).
SETTING_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(TrackingSetting)
                                        if f.name != 'model')
OPTION_PREFIX = 'predictor_options.'
#: Row fields besides the setting's own, in the order of rows.csv.
RESULT_FIELDS = ('e_rms_static_mm', 'e_rms_tracking_mm', 'reduction', 'fraction_of_oracle',
                 'fraction_of_ideal', 'lag_estimate_s', 'real_time_factor', 'duration_s')
ROW_FIELDS = ('trace', 'format', 'setting', 'kind', *SETTING_FIELDS, *RESULT_FIELDS)
#: Fields of a row that are timings, which differ from run to run.
TIMING_FIELDS = ('real_time_factor',)


# ---------------------------------------------------------------- the study file


@dataclass(frozen=True)
class TraceSource:
    """One entry of ``traces:``: a file, a folder of files (``glob``), or bags."""

    path: Path
    format: TraceKind
    glob: str | None = None


@dataclass(frozen=True)
class TraceFile:
    """One trace of a study: where it is and how to read it; ``name`` is the file's stem
    (a bag's folder name), unique in the study."""

    name: str
    path: Path
    format: TraceKind

    def load(self, duration_s: float | None = None) -> Trace:
        """Read the trace (its first ``duration_s`` only, if given).

        Raises:
            TraceFormatError: an unreadable file.
        """
        trace = (load_trace_bag(self.path) if self.format == 'bag'
                 else load_trace(self.path, self.format))
        if trace.name != self.name:
            trace = Trace(self.name, trace.t_s, trace.position_m)
        return trace.head(duration_s) if duration_s is not None else trace


@dataclass(frozen=True)
class StudySetting:
    """A named setting; ``base`` is its entry in ``settings:`` and ``grid`` its values of
    that entry's grid (key as written → value), empty for a plain setting."""

    name: str
    base: str
    grid: Mapping[str, Any]
    setting: TrackingSetting

    def fields(self) -> dict[str, Any]:
        """The setting's fields as plain values (lists, dicts), as the rows carry them."""
        return setting_fields(self.setting)


@dataclass(frozen=True)
class Family:
    """A tuned family for cross-validation: the members of ``base``'s grid, which differ in
    the ``tune`` keys (hyper-parameters) and in the others (conditions, e.g. latency_s).
    With ``per_latency`` the hyper-parameters are chosen for each condition on its own;
    otherwise one choice serves every condition (the best mean of the medians)."""

    base: str
    tune: tuple[str, ...]
    per_latency: bool = False
    #: A setting (its grid's conditions must match) that a choice must not fall more than
    #: ``margin`` below on any training trace (see :func:`choose`); None: no such bound.
    never_worse_than: str | None = None
    margin: float = 0.01


@dataclass(frozen=True)
class Study:
    """A loaded, checked study file."""

    path: Path
    sources: tuple[TraceSource, ...]
    traces: tuple[TraceFile, ...]
    settings: tuple[StudySetting, ...]
    references: tuple[Reference, ...] = REFERENCES
    targets: Mapping[str, float] = field(default_factory=dict)
    families: tuple[Family, ...] = ()
    plant_params: Path | None = None
    control_period_s: float = CONTROL_PERIOD_S

    def setting(self, name: str) -> StudySetting:
        """The setting named ``name`` (KeyError if none)."""
        for s in self.settings:
            if s.name == name:
                return s
        raise KeyError(name)

    def members(self, base: str) -> list[StudySetting]:
        """The settings expanded from ``settings.<base>``, in grid order."""
        return [s for s in self.settings if s.base == base]

    def reference_names(self) -> list[str]:
        """The names of the reference rows of each trace."""
        return _reference_names(self.settings, self.references)

    def plant_parameters(self) -> PlantParameters:
        """The couch the study runs on: ``plant_params`` or the packaged hexapod."""
        if self.plant_params is None:
            return default_parameters('hexapod')
        return PlantParameters.load(self.plant_params)

    def select(self, names: Iterable[str]) -> Study:
        """The study with only the settings ``names`` (or entries of ``settings:``), their
        targets and the families left whole.

        Raises:
            StudyError: a name that is no setting.
        """
        names = list(names)
        unknown = [n for n in names if n not in {s.name for s in self.settings}
                   and n not in {s.base for s in self.settings}]
        if unknown:
            raise StudyError(f'{self.path}: no setting {unknown[0]}; the study has '
                             f'{", ".join(s.name for s in self.settings)}')
        kept = tuple(s for s in self.settings if s.name in names or s.base in names)
        kept_names = {s.name for s in kept}
        families = tuple(f for f in self.families
                         if {s.name for s in self.members(f.base)} <= kept_names)
        return dataclasses.replace(
            self, settings=kept, families=families,
            targets={k: v for k, v in self.targets.items() if k in kept_names})

    def with_families(self, families: Sequence[Family]) -> Study:
        return dataclasses.replace(self, families=tuple(families))

    def default_families(self) -> list[Family]:
        """Every setting whose grid has a key other than latency_s, tuned on those keys
        (what ``--cross-validate`` uses when the file names no family)."""
        families = []
        for base in dict.fromkeys(s.base for s in self.settings):
            keys = [k for k in self.members(base)[0].grid if k != 'latency_s']
            if keys:
                families.append(Family(base, tuple(keys)))
        return families


def _where(path: Path, key: str) -> str:
    return f'{path}: {key}' if key else str(path)


def _fail(path: Path, key: str, message: str) -> StudyError:
    return StudyError(f'{_where(path, key)}: {message}')


def _mapping(value: Any, path: Path, key: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise _fail(path, key, f'expected a mapping, got {type(value).__name__} {value!r}')
    bad = [k for k in value if not isinstance(k, str)]
    if bad:
        raise _fail(path, key, f'keys must be strings, got {bad[0]!r}')
    return value


def _known_keys(data: Mapping[str, Any], allowed: Iterable[str], path: Path, key: str) -> None:
    allowed = tuple(allowed)
    unknown = [k for k in data if k not in allowed]
    if unknown:
        where = f'{key}.{unknown[0]}' if key else unknown[0]
        raise _fail(path, where, f'unknown key; known: {", ".join(allowed)}')


def _plain(value: Any) -> Any:
    """Tuples as lists and mappings as dicts, for JSON."""
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    return value


_HINTS = typing.get_type_hints(TrackingSetting)


def _coerce(name: str, value: Any, hint: Any, path: Path, key: str) -> Any:
    """``value`` of a study file as the type of TrackingSetting field ``name`` (``hint``)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        others = [a for a in args if a is not type(None)]
        if len(others) == 1:
            return _coerce(name, value, others[0], path, key)
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _fail(path, key, f'expected a number, got {value!r}')
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _fail(path, key, f'expected an integer, got {value!r}')
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise _fail(path, key, f'expected true or false, got {value!r}')
        return value
    if hint is str:
        if not isinstance(value, str):
            raise _fail(path, key, f'expected a string, got {value!r}')
        return value
    if origin is tuple:
        if isinstance(value, str) or not isinstance(value, list | tuple):
            raise _fail(path, key, f'expected a list, got {value!r}')
        item = args[0] if args else Any
        return tuple(_coerce(name, v, item, path, f'{key}[{i}]') for i, v in enumerate(value))
    if origin is not None and isinstance(origin, type) and issubclass(origin, Mapping):
        return dict(_mapping(value, path, key))
    return value


def _build_setting(fields: Mapping[str, Any], path: Path, key: str) -> TrackingSetting:
    """A TrackingSetting from a study file's fields, checked as the loop will use it."""
    values = {}
    for name, value in fields.items():
        values[name] = _coerce(name, value, _HINTS[name], path, f'{key}.{name}')
    predictor = values.get('predictor')
    if predictor is not None:
        try:
            predictor_name(predictor)
        except ValueError as err:
            raise _fail(path, f'{key}.predictor', str(err)) from err
    setting = TrackingSetting(**values)
    try:
        setting.check()
        setting.controller()  # the predictor with its options, directions, lead and lag
    except (SimError, ValueError) as err:
        raise _fail(path, key, str(err)) from err
    return setting


def _label(value: Any) -> str:
    """A grid value as it appears in a setting's name."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if value is None:
        return 'none'
    if isinstance(value, float):
        return f'{value:g}'
    if isinstance(value, list | tuple):
        return '+'.join(_label(v) for v in value)
    if isinstance(value, dict):
        return json.dumps(value, separators=(',', ':'), sort_keys=True)
    return str(value)


def _grid_labels(keys: Sequence[str]) -> dict[str, str]:
    """Each grid key's label in names: the option's name for predictor_options.X, unless two
    keys would then look alike."""
    short = {k: k.removeprefix(OPTION_PREFIX) for k in keys}
    if len(set(short.values())) < len(short) or set(short.values()) & (set(keys) - set(short)):
        return {k: k for k in keys}
    return short


def _expand(base: str, spec: Mapping[str, Any], defaults: Mapping[str, Any], path: Path,
            ) -> list[StudySetting]:
    key = f'settings.{base}'
    spec = _mapping(spec, path, key)
    _known_keys(spec, (*SETTING_FIELDS, 'grid'), path, key)
    grid = _mapping(spec.get('grid'), path, f'{key}.grid')
    for gkey, values in grid.items():
        name = gkey.removeprefix(OPTION_PREFIX) if gkey.startswith(OPTION_PREFIX) else None
        if name is None and (gkey not in SETTING_FIELDS or gkey == 'predictor_options'):
            raise _fail(path, f'{key}.grid.{gkey}', 'unknown key; a grid varies a setting '
                        f'field ({", ".join(f for f in SETTING_FIELDS if f != "predictor_options")})'
                        f' or a predictor option ({OPTION_PREFIX}NAME)')
        if name == '':
            raise _fail(path, f'{key}.grid.{gkey}', 'no option name after predictor_options.')
        if not isinstance(values, list) or not values:
            raise _fail(path, f'{key}.grid.{gkey}', f'expected a non-empty list of values, '
                        f'got {values!r}')
        if gkey in spec:
            raise _fail(path, f'{key}.grid.{gkey}', f'{gkey} is set in {key} as well; give it '
                        'in one place')
        option = gkey.removeprefix(OPTION_PREFIX)
        if name is not None and option in _mapping(spec.get('predictor_options'), path,
                                                   f'{key}.predictor_options'):
            raise _fail(path, f'{key}.grid.{gkey}', f'predictor option {option} is set in '
                        f'{key}.predictor_options as well; give it in one place')
    base_fields = {**defaults, **{k: v for k, v in spec.items() if k != 'grid'}}
    options = {**_mapping(defaults.get('predictor_options'), path, 'defaults.predictor_options'),
               **_mapping(spec.get('predictor_options'), path, f'{key}.predictor_options')}
    if options:
        base_fields['predictor_options'] = options
    if not grid:
        return [StudySetting(base, base, {}, _build_setting(base_fields, path, key))]
    labels = _grid_labels(list(grid))
    out = []
    for combination in itertools.product(*grid.values()):
        assignment = dict(zip(grid, combination))
        fields = dict(base_fields)
        member_options = dict(options)
        for gkey, value in assignment.items():
            if gkey.startswith(OPTION_PREFIX):
                member_options[gkey.removeprefix(OPTION_PREFIX)] = value
            else:
                fields[gkey] = value
        if member_options:
            fields['predictor_options'] = member_options
        name = base + '[' + ','.join(f'{labels[k]}={_label(v)}' for k, v in assignment.items()) + ']'
        out.append(StudySetting(name, base, assignment,
                                _build_setting(fields, path, f'settings.{name}')))
    return out


def _list_traces(source: TraceSource, study_path: Path, key: str) -> list[TraceFile]:
    path = source.path
    if source.format == 'bag':
        if (path / 'metadata.yaml').is_file():
            return [TraceFile(path.name, path, 'bag')]
        if not path.is_dir():
            raise _fail(study_path, f'{key}.path', f'{path} is no bag and no folder of bags')
        found = [p for p in sorted(path.glob(source.glob or DEFAULT_GLOBS['bag']))
                 if (p / 'metadata.yaml').is_file()]
        return [TraceFile(p.name, p, 'bag') for p in found]
    if path.is_file():
        if source.glob is not None:
            raise _fail(study_path, f'{key}.glob', f'{path} is a file; a glob needs a folder')
        return [TraceFile(path.stem, path, source.format)]
    if not path.is_dir():
        raise _fail(study_path, f'{key}.path', f'no such file or folder: {path}')
    found = [p for p in sorted(path.glob(source.glob or DEFAULT_GLOBS[source.format]))
             if p.is_file()]
    return [TraceFile(p.stem, p, source.format) for p in found]


def _sources(value: Any, path: Path) -> tuple[list[TraceSource], list[TraceFile]]:
    if not isinstance(value, list) or not value:
        raise _fail(path, 'traces', f'expected a non-empty list of {{path, format, glob}}, '
                    f'got {value!r}')
    sources, traces = [], []
    seen: dict[str, Path] = {}
    for i, entry in enumerate(value):
        key = f'traces[{i}]'
        entry = _mapping(entry, path, key)
        _known_keys(entry, TRACE_KEYS, path, key)
        for needed in ('path', 'format'):
            if needed not in entry:
                raise _fail(path, key, f'{needed} is missing')
        if not isinstance(entry['path'], str):
            raise _fail(path, f'{key}.path', f'expected a path, got {entry["path"]!r}')
        fmt = entry['format']
        if fmt not in TRACE_KINDS:
            raise _fail(path, f'{key}.format', f'unknown format {fmt!r}; known: '
                        f'{", ".join(TRACE_KINDS)}')
        glob = entry.get('glob')
        if glob is not None and (not isinstance(glob, str) or not glob):
            raise _fail(path, f'{key}.glob', f'expected a pattern such as "*.txt", got {glob!r}')
        source = TraceSource((path.parent / entry['path']).resolve(), fmt, glob)
        listed = _list_traces(source, path, key)
        if not listed:
            pattern = glob or DEFAULT_GLOBS[source.format]
            raise _fail(path, key, f'no {fmt} trace in {source.path} (pattern {pattern!r})')
        for trace in listed:
            if trace.name in seen and seen[trace.name] != trace.path:
                raise _fail(path, key, f'two traces named {trace.name}: {seen[trace.name]} and '
                            f'{trace.path} (results are keyed by the name)')
            if trace.name not in seen:
                seen[trace.name] = trace.path
                traces.append(trace)
        sources.append(source)
    return sources, traces


def _references(value: Any, path: Path) -> tuple[Reference, ...]:
    if value is None:
        return ()
    if not isinstance(value, list) or any(v not in REFERENCES for v in value):
        raise _fail(path, 'references', f'expected a list of {", ".join(REFERENCES)}, '
                    f'got {value!r}')
    return tuple(r for r in REFERENCES if r in value)


def _targets(value: Any, path: Path, settings: Sequence[StudySetting]) -> dict[str, float]:
    targets: dict[str, float] = {}
    names = {s.name for s in settings}
    bases = {s.base for s in settings}
    for name, target in _mapping(value, path, 'targets').items():
        if name not in names and name not in bases:
            raise _fail(path, f'targets.{name}', 'no such setting')
        if isinstance(target, bool) or not isinstance(target, int | float) or \
                not (math.isfinite(target) and target <= 1.0):
            raise _fail(path, f'targets.{name}', f'expected a median reduction <= 1 (0.8 for '
                        f'80 %), got {target!r}')
        if name in bases and name not in names:
            for s in settings:
                if s.base == name:
                    targets[s.name] = float(target)
        else:
            targets[name] = float(target)
    return targets


def _families(value: Any, path: Path, settings: Sequence[StudySetting]) -> list[Family]:
    families = []
    for base, spec in _mapping(value, path, 'cross_validation').items():
        key = f'cross_validation.{base}'
        members = [s for s in settings if s.base == base]
        if not members:
            raise _fail(path, key, 'no such setting')
        grid = list(members[0].grid)
        if not grid:
            raise _fail(path, key, 'not a grid: a tuned family is a setting with a grid over '
                        'its hyper-parameters')
        spec = _mapping(spec, path, key)
        _known_keys(spec, CV_KEYS, path, key)
        tune = spec.get('tune', [k for k in grid if k != 'latency_s'])
        if isinstance(tune, str):
            tune = [tune]
        if not isinstance(tune, list) or not tune or any(k not in grid for k in tune):
            raise _fail(path, f'{key}.tune', f'expected a non-empty list of the grid\'s keys '
                        f'({", ".join(grid)}), got {tune!r}')
        per_latency = spec.get('per_latency', False)
        if not isinstance(per_latency, bool):
            raise _fail(path, f'{key}.per_latency', f'expected true or false, got {per_latency!r}')
        floor = spec.get('never_worse_than')
        if floor is not None:
            floor_members = [s for s in settings if s.base == floor]
            if not isinstance(floor, str) or not floor_members:
                raise _fail(path, f'{key}.never_worse_than', f'no such setting: {floor!r}')
            wanted = {_assignment_label({k: v for k, v in m.grid.items() if k not in tune})
                      for m in members}
            have = {_assignment_label(m.grid) for m in floor_members}
            if not wanted <= have:
                raise _fail(path, f'{key}.never_worse_than',
                            f'{floor} has no member for the conditions '
                            f'{", ".join(sorted(wanted - have))}')
        margin = spec.get('margin', 0.01)
        if (isinstance(margin, bool) or not isinstance(margin, (int, float))
                or not (math.isfinite(margin) and margin >= 0.0)):
            raise _fail(path, f'{key}.margin', f'expected a fraction >= 0, got {margin!r}')
        families.append(Family(base, tuple(tune), per_latency, floor, float(margin)))
    return families


def load_study(path: str | Path) -> Study:
    """Read and check a study file; the traces are listed (not read).

    Raises:
        StudyError: an unreadable file, an unknown key, a value the loop cannot run with
            (predictor, option, latency, direction, ...), a missing folder, no trace.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding='utf-8')
    except OSError as err:
        raise StudyError(f'{path}: cannot read the study file: {err.strerror}') from err
    except UnicodeDecodeError as err:
        raise StudyError(f'{path}: not a text file ({err.reason})') from err
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise StudyError(f'{path}: not valid YAML: {err}') from err
    data = _mapping(data, path, '')
    _known_keys(data, TOP_KEYS, path, '')
    for needed in ('traces', 'settings'):
        if needed not in data:
            raise _fail(path, needed, 'missing')
    sources, traces = _sources(data['traces'], path)
    defaults = _mapping(data.get('defaults'), path, 'defaults')
    _known_keys(defaults, SETTING_FIELDS, path, 'defaults')
    specs = _mapping(data['settings'], path, 'settings')
    if not specs:
        raise _fail(path, 'settings', 'no setting')
    settings: list[StudySetting] = []
    for base, spec in specs.items():
        for s in _expand(base, spec, defaults, path):
            if any(s.name == other.name for other in settings):
                raise _fail(path, f'settings.{base}', f'a second setting named {s.name}')
            settings.append(s)
    references = _references(data.get('references', list(REFERENCES)), path)
    names = {s.name for s in settings}
    clash = [name for name in _reference_names(settings, references) if name in names]
    if clash:
        raise _fail(path, 'settings', f'{clash[0]} is the name of a reference')
    plant_params = None
    if data.get('plant_params') is not None:
        if not isinstance(data['plant_params'], str):
            raise _fail(path, 'plant_params', f'expected a path, got {data["plant_params"]!r}')
        plant_params = (path.parent / data['plant_params']).resolve()
        try:
            PlantParameters.load(plant_params)
        except SimError as err:
            raise _fail(path, 'plant_params', str(err)) from err
    period = data.get('control_period_s', CONTROL_PERIOD_S)
    if isinstance(period, bool) or not isinstance(period, int | float) or \
            not (math.isfinite(period) and 0.0 < period <= 1.0):
        raise _fail(path, 'control_period_s', f'expected seconds in (0, 1], got {period!r}')
    return Study(path=path, sources=tuple(sources), traces=tuple(traces),
                 settings=tuple(settings), references=references,
                 targets=_targets(data.get('targets'), path, settings),
                 families=tuple(_families(data.get('cross_validation'), path, settings)),
                 plant_params=plant_params, control_period_s=float(period))


# ---------------------------------------------------------------- references


def canonical_directions(directions: Iterable[str]) -> tuple[str, ...]:
    """Directions in axis order (lateral, longitudinal, vertical), so that equal sets match."""
    names = {axis: name for name, axis in AXES.items()}
    return tuple(names[a] for a in direction_axes(directions))


def _reference_groups(settings: Sequence[StudySetting]) -> list[tuple[str, ...]]:
    """The distinct tracked directions of the settings, in order of appearance."""
    return list(dict.fromkeys(canonical_directions(s.setting.directions) for s in settings))


def reference_name(kind: Reference, directions: tuple[str, ...], several: bool) -> str:
    """``oracle``, or ``oracle[longitudinal+vertical]`` when the settings track different
    directions (the references are per trace and per tracked directions)."""
    return f'{kind}[{"+".join(directions)}]' if several else kind


def _reference_names(settings: Sequence[StudySetting],
                     references: Sequence[Reference]) -> list[str]:
    groups = _reference_groups(settings)
    return [reference_name(k, d, len(groups) > 1) for k in references for d in groups]


def oracle_setting(trace: Trace, directions: tuple[str, ...]) -> TrackingSetting:
    """The oracle's setting: the study's loop with the true future as the forecast.

    Latency and imaging rate do not matter to it (it ignores the samples); the controller
    starts with the first one, at once.
    """
    return TrackingSetting(latency_s=0.0, predict=True, predictor='oracle',
                           directions=directions, lead_fraction=ORACLE_LEAD_FRACTION,
                           model=OraclePredictor(trace))


# ---------------------------------------------------------------- tasks


@dataclass(frozen=True)
class Task:
    """One trace and several settings (and references): one ``evaluate_many``.

    ``settings`` are (name, setting); ``oracles`` and ``ideals`` are (name, directions).
    The trace travels with the task, so that a remote worker needs no access to the files.
    """

    index: int
    trace: Trace
    trace_format: str
    settings: tuple[tuple[str, TrackingSetting], ...]
    oracles: tuple[tuple[str, tuple[str, ...]], ...] = ()
    ideals: tuple[tuple[str, tuple[str, ...]], ...] = ()
    params: PlantParameters | None = None
    control_period_s: float = CONTROL_PERIOD_S

    @property
    def loops(self) -> int:
        return len(self.settings) + len(self.oracles)

    @property
    def rows(self) -> int:
        return self.loops + len(self.ideals)

    @property
    def cost(self) -> float:
        """Couch-seconds to simulate: what the task's run time is roughly proportional to."""
        return self.trace.duration_s * (self.loops + BATCH_OVERHEAD_LOOPS)


def setting_fields(setting: TrackingSetting) -> dict[str, Any]:
    """A setting's fields as plain values (lists, dicts), as the rows carry them; the
    predictor by the name the loop ran (``none`` without prediction, aliases resolved)."""
    fields = {name: _plain(getattr(setting, name)) for name in SETTING_FIELDS}
    fields['predictor'] = setting.predictor_label()
    return fields


def _setting_row(trace: Trace, fmt: str, name: str, kind: RowKind, setting: TrackingSetting,
                 ) -> dict[str, Any]:
    return {'trace': trace.name, 'format': fmt, 'setting': name, 'kind': kind,
            **setting_fields(setting)}


def run_task(task: Task) -> list[dict[str, Any]]:
    """Run one task: its settings and oracles in one batch of plants, its ideal couches.

    Returns:
        One row per setting and reference, without the fractions (``finish_rows``).
    """
    params = task.params or default_parameters('hexapod')
    trace = task.trace
    loops: list[tuple[str, RowKind, TrackingSetting]] = \
        [(name, 'setting', s) for name, s in task.settings]
    loops += [(name, 'oracle', oracle_setting(trace, d)) for name, d in task.oracles]
    results = evaluate_many(trace, [s for _, _, s in loops], params, task.control_period_s)
    rows = []
    for (name, kind, setting), result in zip(loops, results):
        row = _setting_row(trace, task.trace_format, name, kind, setting)
        row.update(e_rms_static_mm=result.e_rms_static_mm,
                   e_rms_tracking_mm=result.e_rms_tracking_mm, reduction=result.reduction,
                   lag_estimate_s=result.lag_estimate_s,
                   real_time_factor=result.real_time_factor, duration_s=trace.duration_s)
        rows.append(row)
    speed, accel = cartesian_limits(params)
    for name, directions in task.ideals:
        started = time.perf_counter()
        ideal = ideal_couch(trace, directions, speed, accel)
        wall = time.perf_counter() - started
        row = {'trace': trace.name, 'format': task.trace_format, 'setting': name,
               'kind': 'ideal', **dict.fromkeys(SETTING_FIELDS)}
        row.update(latency_s=0.0, predict=False, predictor='ideal', directions=list(directions),
                   e_rms_static_mm=ideal.e_rms_static_mm,
                   e_rms_tracking_mm=ideal.e_rms_tracking_mm, reduction=ideal.reduction,
                   lag_estimate_s=0.0, real_time_factor=trace.duration_s / max(wall, 1e-9),
                   duration_s=trace.duration_s)
        rows.append(row)
    return rows


#: The cost of a batch of plants beyond its loops, in loops: what one more task of the
#: same trace costs beside its settings (measured: ten settings of the liver study on a
#: 60 s trace took 18.8 s of CPU in one batch, 26.1 s one at a time).
BATCH_OVERHEAD_LOOPS = 0.3


def _split(items: Sequence[Any], parts: int) -> list[list[Any]]:
    """``items`` in ``parts`` contiguous runs of nearly equal length."""
    parts = max(1, min(parts, len(items)))
    size, extra = divmod(len(items), parts)
    out, start = [], 0
    for i in range(parts):
        end = start + size + (1 if i < extra else 0)
        out.append(list(items[start:end]))
        start = end
    return out


def _makespan(costs: Sequence[float], workers: int) -> float:
    """The finishing time of ``costs`` run longest first on ``workers`` (greedy)."""
    loads = [0.0] * max(1, min(workers, len(costs)))
    for cost in sorted(costs, reverse=True):
        heapq.heapreplace(loads, loads[0] + cost)
    return max(loads)


def split_counts(durations: Sequence[float], loops: int, workers: int) -> list[int]:
    """Into how many tasks to split each trace's ``loops`` settings.

    A task of n settings on a trace of duration d costs d × (n + ``BATCH_OVERHEAD_LOOPS``):
    one batch is cheaper per setting than several, but the longest trace must not keep
    one worker busy while the others idle. Every bound on a task's cost gives each trace
    the fewest tasks within it; the bound chosen is the one whose tasks, run longest
    first on ``workers``, finish first (of equals, the one with the fewest tasks).
    """
    if not durations or loops < 1:
        return [1] * len(durations)

    def cost(duration: float, parts: int) -> float:
        return duration * (math.ceil(loops / parts) + BATCH_OVERHEAD_LOOPS)

    def parts_within(duration: float, bound: float) -> int:
        per_task = math.floor(bound / duration - BATCH_OVERHEAD_LOOPS + 1e-9) if duration > 0 \
            else loops
        return loops if per_task < 1 else math.ceil(loops / min(per_task, loops))

    bounds = sorted({cost(d, n) for d in durations for n in range(1, loops + 1)}, reverse=True)
    best: tuple[float, int, list[int]] | None = None
    for bound in bounds:
        counts = [parts_within(d, bound) for d in durations]
        costs = [cost(d, n) for d, n in zip(durations, counts) for _ in range(n)]
        if best is not None and math.fsum(costs) / workers >= best[0]:
            break  # more tasks only add overhead from here on: no later bound can win
        key = (_makespan(costs, workers), sum(counts), counts)
        if best is None or key[:2] < best[:2]:
            best = key
    assert best is not None
    return best[2]


def plan_tasks(study: Study, traces: Sequence[tuple[TraceFile, Trace]], workers: int,
               params: PlantParameters | None = None) -> list[Task]:
    """Tasks of (trace, settings and oracles), longest first (:func:`split_counts`); a
    trace's ideal couches go with its first task."""
    groups = _reference_groups(study.settings)
    several = len(groups) > 1
    oracles = [(reference_name('oracle', d, several), d) for d in groups] \
        if 'oracle' in study.references else []
    ideals = [(reference_name('ideal', d, several), d) for d in groups] \
        if 'ideal' in study.references else []
    loops: list[tuple[str, TrackingSetting | None, tuple[str, ...]]] = \
        [(s.name, s.setting, ()) for s in study.settings] + [(n, None, d) for n, d in oracles]
    counts = split_counts([trace.duration_s for _, trace in traces], len(loops), workers)
    tasks: list[Task] = []
    for (source, trace), count in zip(traces, counts):
        for i, part in enumerate(_split(loops, count)):
            tasks.append(Task(
                index=0, trace=trace, trace_format=source.format,
                settings=tuple((n, s) for n, s, _ in part if s is not None),
                oracles=tuple((n, d) for n, s, d in part if s is None),
                ideals=tuple(ideals) if i == 0 else (),
                params=params, control_period_s=study.control_period_s))
    tasks.sort(key=lambda t: -t.cost)  # stable: equal costs keep the study's order
    return [dataclasses.replace(t, index=i) for i, t in enumerate(tasks)]


# ---------------------------------------------------------------- executors


class Executor(Protocol):
    """Runs tasks somewhere; yields (task, rows) as each finishes."""

    description: str

    @property
    def workers(self) -> int:
        """How many tasks it runs at once."""

    def run(self, tasks: Sequence[Task]) -> Iterator[tuple[Task, list[dict[str, Any]]]]:
        """Run every task, yielding each with its rows as it finishes."""


class SerialExecutor:
    """Every task in this process, one after the other (``--jobs 1``)."""

    description = 'serial'

    @property
    def workers(self) -> int:
        return 1

    def run(self, tasks: Sequence[Task]) -> Iterator[tuple[Task, list[dict[str, Any]]]]:
        for task in tasks:
            yield task, run_task(task)


# ---------------------------------------------------------------- running a study


@dataclass
class StudyRun:
    """What :func:`run_study` returns: the rows, the traces' table and how it ran."""

    study: Study
    rows: list[dict[str, Any]]
    traces: list[dict[str, Any]]
    wall_s: float
    executor: str
    workers: int
    tasks: int


def load_traces(study: Study, limit: int | None = None, duration_s: float | None = None,
                ) -> list[tuple[TraceFile, Trace]]:
    """Read the study's traces (the first ``limit``, each its first ``duration_s``).

    Raises:
        StudyError: a bad limit or duration.
        TraceFormatError: an unreadable trace.
    """
    if limit is not None and limit < 1:
        raise StudyError(f'the trace limit must be >= 1, got {limit}')
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0.0):
        raise StudyError(f'the duration must be > 0 s, got {duration_s!r}')
    files = study.traces[:limit] if limit is not None else study.traces
    return [(f, f.load(duration_s)) for f in files]


def finish_rows(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Add each row's reduction as a fraction of its trace's oracle and ideal couch (same
    directions); None where the study has no such reference or its reduction is <= 0."""
    refs: dict[tuple[str, str, tuple[str, ...]], float] = {}
    for row in rows:
        if row['kind'] in REFERENCES:
            refs[(row['trace'], row['kind'], canonical_directions(row['directions']))] = \
                row['reduction']
    out = []
    for row in rows:
        row = dict(row)
        directions = canonical_directions(row['directions'])
        for kind in REFERENCES:
            ref = refs.get((row['trace'], kind, directions))
            row[f'fraction_of_{kind}'] = row['reduction'] / ref if ref and ref > 0.0 else None
        out.append({k: row.get(k) for k in ROW_FIELDS})
    return out


def run_study(study: Study, traces: Sequence[tuple[TraceFile, Trace]], executor: Executor,
              on_done: Callable[[Task], None] | None = None) -> StudyRun:
    """Run every setting and reference of ``study`` on ``traces`` (:func:`load_traces`).

    Rows come in the study's order (trace, then setting, then references), whichever
    executor ran them and in whatever order the tasks finished.
    """
    if study.families and len(traces) < 2:
        raise StudyError(f'{study.path}: cross-validation leaves one trace out: it needs at '
                         f'least two traces, the study has {len(traces)}')
    params = study.plant_parameters()
    tasks = plan_tasks(study, traces, executor.workers,
                       None if study.plant_params is None else params)
    started = time.perf_counter()
    rows: list[dict[str, Any]] = []
    for task, task_rows in executor.run(tasks):
        rows.extend(task_rows)
        if on_done is not None:
            on_done(task)
    wall = time.perf_counter() - started
    trace_order = {f.name: i for i, (f, _) in enumerate(traces)}
    setting_order = {s.name: i for i, s in enumerate(study.settings)}
    ref_names = study.reference_names()
    setting_order.update({n: len(setting_order) + i for i, n in enumerate(ref_names)})
    rows.sort(key=lambda r: (trace_order[r['trace']], setting_order[r['setting']]))
    table = [{'trace': f.name, 'format': f.format, 'path': str(f.path),
              'duration_s': t.duration_s, 'samples': int(t.t_s.size)} for f, t in traces]
    return StudyRun(study, finish_rows(rows), table, wall, executor.description,
                    executor.workers, len(tasks))


# ---------------------------------------------------------------- cross-validation


@dataclass(frozen=True)
class LotoResult:
    """Leave-one-trace-out over candidates (each a list of setting names, one per condition).

    ``per_trace``: (trace left out, index of the candidate chosen on the others, its
    reductions on the left-out trace per condition); ``loto_median``: per condition, the
    median of those held-out reductions; ``chosen_on_all`` and ``full_set_median``: the
    candidate chosen on every trace and its medians per condition.
    """

    per_trace: tuple[tuple[str, int, tuple[float, ...]], ...]
    loto_median: tuple[float, ...]
    chosen_on_all: int
    full_set_median: tuple[float, ...]


def score(table: Mapping[str, Mapping[str, float]], candidate: Sequence[str],
          traces: Sequence[str]) -> float:
    """Mean over the candidate's settings (conditions) of its median reduction on ``traces``."""
    return statistics.fmean(statistics.median(table[s][t] for t in traces) for s in candidate)


def shortfall(table: Mapping[str, Mapping[str, float]], candidate: Sequence[str],
              floor: Sequence[str], traces: Sequence[str]) -> float:
    """How far the candidate falls below the floor's settings (one per condition, in the
    same order) at worst on ``traces``: the largest floor − candidate reduction, or 0."""
    return max([0.0] + [table[f][t] - table[c][t] for c, f in zip(candidate, floor) for t in traces])


def choose(table: Mapping[str, Mapping[str, float]], candidates: Sequence[Sequence[str]],
           traces: Sequence[str], floor: Sequence[str] | None = None, margin: float = 0.0) -> int:
    """The candidate with the best :func:`score` on ``traces``; the first of equals.

    With a ``floor`` (settings, one per condition) only the candidates whose
    :func:`shortfall` below it is at most ``margin`` on every trace compete; if none is,
    the one that falls least below it.
    """
    pool = list(range(len(candidates)))
    if floor is not None:
        falls = [shortfall(table, c, floor, traces) for c in candidates]
        pool = [i for i in pool if falls[i] <= margin + 1e-12]
        if not pool:
            return min(range(len(candidates)), key=lambda i: falls[i])
    best, best_score = pool[0], -math.inf
    for i in pool:
        value = score(table, candidates[i], traces)
        if value > best_score:
            best, best_score = i, value
    return best


def leave_one_trace_out(table: Mapping[str, Mapping[str, float]],
                        candidates: Sequence[Sequence[str]], traces: Sequence[str],
                        floor: Sequence[str] | None = None, margin: float = 0.0) -> LotoResult:
    """Choose on all traces but one, score on that one, for each trace.

    Args:
        table: setting name → trace → reduction.
        candidates: the family's choices of hyper-parameters; each is the list of its
            settings, one per condition (latency), in the same order for every candidate.
        traces: at least two.
        floor, margin: see :func:`choose`.

    Raises:
        StudyError: fewer than two traces, no candidate, or candidates of unequal length.
    """
    traces = list(traces)
    if len(traces) < 2:
        raise StudyError(f'leave-one-trace-out needs at least two traces, got {len(traces)}')
    if not candidates or len({len(c) for c in candidates}) != 1 or not candidates[0]:
        raise StudyError('leave-one-trace-out needs candidates with the same conditions')
    per_trace = []
    for left_out in traces:
        others = [t for t in traces if t != left_out]
        chosen = choose(table, candidates, others, floor, margin)
        per_trace.append((left_out, chosen,
                          tuple(float(table[s][left_out]) for s in candidates[chosen])))
    conditions = len(candidates[0])
    loto = tuple(float(statistics.median(held[c] for _, _, held in per_trace))
                 for c in range(conditions))
    best = choose(table, candidates, traces, floor, margin)
    full = tuple(float(statistics.median(table[s][t] for t in traces)) for s in candidates[best])
    return LotoResult(tuple(per_trace), loto, best, full)


def _assignment_label(assignment: Mapping[str, Any]) -> str:
    labels = _grid_labels(list(assignment))
    return ','.join(f'{labels[k]}={_label(v)}' for k, v in assignment.items()) or '-'


def cross_validate(study: Study, family: Family, table: Mapping[str, Mapping[str, float]],
                   traces: Sequence[str]) -> dict[str, Any]:
    """The leave-one-trace-out report of one family, per group of conditions that share a
    choice (all of them, or each on its own with ``per_latency``)."""
    members = study.members(family.base)
    conditions: dict[str, dict[str, StudySetting]] = {}  # condition → hyper label → member
    hyper_labels: list[str] = []
    for m in members:
        hyper = {k: v for k, v in m.grid.items() if k in family.tune}
        rest = {k: v for k, v in m.grid.items() if k not in family.tune}
        h, c = _assignment_label(hyper), _assignment_label(rest)
        conditions.setdefault(c, {})[h] = m
        if h not in hyper_labels:
            hyper_labels.append(h)
    groups = [[c] for c in conditions] if family.per_latency else [list(conditions)]
    floors = ({_assignment_label(m.grid): m.name for m in study.members(family.never_worse_than)}
              if family.never_worse_than is not None else None)
    out_groups = []
    for group in groups:
        candidates = [[conditions[c][h].name for c in group] for h in hyper_labels]
        floor = [floors[c] for c in group] if floors is not None else None
        result = leave_one_trace_out(table, candidates, traces, floor, family.margin)
        out_groups.append({
            'conditions': group,
            'candidates': hyper_labels,
            'per_trace': [{'trace': t, 'chosen': hyper_labels[i],
                           'settings': candidates[i],
                           'held_out_reduction': dict(zip(group, held)),
                           'held_out_above_floor': (
                               {c: h - float(table[f][t]) for c, h, f in zip(group, held, floor)}
                               if floor is not None else None)}
                          for t, i, held in result.per_trace],
            'loto_median': dict(zip(group, result.loto_median)),
            'chosen_on_all': hyper_labels[result.chosen_on_all],
            'chosen_settings': candidates[result.chosen_on_all],
            'full_set_median': dict(zip(group, result.full_set_median)),
        })
    return {'tune': list(family.tune), 'per_latency': family.per_latency,
            'never_worse_than': family.never_worse_than,
            'margin': family.margin if family.never_worse_than is not None else None,
            'groups': out_groups}


# ---------------------------------------------------------------- summary


def _stats(values: Sequence[float]) -> dict[str, float | None]:
    if not values:
        return {'median': None, 'mean': None, 'min': None}
    return {'median': float(statistics.median(values)), 'mean': float(statistics.fmean(values)),
            'min': float(min(values))}


def _median_or_none(values: Iterable[float | None]) -> float | None:
    present = [v for v in values if v is not None and math.isfinite(v)]
    return float(statistics.median(present)) if present else None


PER_TRACE_FIELDS = ('trace', 'e_rms_static_mm', 'e_rms_tracking_mm', 'reduction',
                    'fraction_of_oracle', 'fraction_of_ideal', 'lag_estimate_s')


def summarize(run: StudyRun) -> dict[str, Any]:
    """The study's summary (``summary.json``).

    ``settings`` and ``references`` map each name to its median, mean and minimum
    reduction over the traces and its per-trace table; a setting also has its fields
    (``options``), its target and whether it was met, and its median fractions of the
    references. ``bench/report_to_md`` reads ``traces`` and ``settings``.
    """
    study = run.study
    traces = [t['trace'] for t in run.traces]
    by_setting: dict[str, list[dict[str, Any]]] = {}
    for row in run.rows:
        by_setting.setdefault(row['setting'], []).append(row)
    settings: dict[str, Any] = {}
    for s in study.settings:
        rows = by_setting.get(s.name, [])
        stats = _stats([r['reduction'] for r in rows])
        target = study.targets.get(s.name)
        median = stats['median']
        settings[s.name] = {
            'options': s.fields(),
            'median_reduction': median,
            'mean_reduction': stats['mean'],
            'min_reduction': stats['min'],
            'median_fraction_of_oracle': _median_or_none(r['fraction_of_oracle'] for r in rows),
            'median_fraction_of_ideal': _median_or_none(r['fraction_of_ideal'] for r in rows),
            'target': target,
            'met': None if target is None or median is None else bool(median >= target),
            'per_trace': [{k: r[k] for k in PER_TRACE_FIELDS} for r in rows],
        }
    references: dict[str, Any] = {}
    for name in study.reference_names():
        rows = by_setting.get(name, [])
        stats = _stats([r['reduction'] for r in rows])
        references[name] = {
            'kind': rows[0]['kind'] if rows else None,
            'directions': rows[0]['directions'] if rows else None,
            'median_reduction': stats['median'], 'mean_reduction': stats['mean'],
            'min_reduction': stats['min'],
            'per_trace': [{k: r[k] for k in ('trace', 'e_rms_static_mm', 'e_rms_tracking_mm',
                                             'reduction', 'lag_estimate_s')} for r in rows],
        }
    table = {name: {r['trace']: r['reduction'] for r in rows}
             for name, rows in by_setting.items()}
    cv = {f.base: cross_validate(study, f, table, traces) for f in study.families}
    met = [v['met'] for v in settings.values() if v['met'] is not None]
    timing = {}
    for trace in traces:
        # A row's real-time factor is its batch's (couch-seconds over the batch's wall
        # time), so duration / factor is its share of that wall time.
        loops = [r for r in run.rows if r['trace'] == trace and r['kind'] != 'ideal']
        wall = math.fsum(r['duration_s'] / r['real_time_factor'] for r in loops)
        if loops and wall > 0.0:
            timing[trace] = {'wall_s': wall, 'loops': len(loops),
                             'real_time_factor': math.fsum(r['duration_s'] for r in loops) / wall}
    return {
        'study': str(study.path),
        'traces': traces,
        'trace_table': run.traces,
        'settings': settings,
        'references': references,
        'targets_met': None if not met else all(met),
        'cross_validation': cv or None,
        'rows': len(run.rows),
        'wall_s': run.wall_s,
        'executor': run.executor,
        'workers': run.workers,
        'tasks': run.tasks,
        'cores': os.cpu_count(),
        'timing': timing,
    }
