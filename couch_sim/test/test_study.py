"""Studies (``couch_sim.evaluation.study``, ``couch_study``): the study file and its checks,
grid names, the references, the task plan, cross-validation as a pure function, the
outputs, and the same rows from every executor (a Dask LocalCluster among them).

Runs use 15 s heads of two liver traces and three settings, so that the file stays fast."""

from __future__ import annotations

import csv
import json
import subprocess
import textwrap
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from couch_interfaces.processes import find_executable
from couch_sim.bags.traces import Trace
from couch_sim.errors import SimError, StudyError
from couch_sim.evaluation import study_cli
from couch_sim.evaluation.evaluate import TrackingSetting
from couch_sim.evaluation.references import (
    OraclePredictor,
    cartesian_limits,
    ideal_couch,
)
from couch_sim.evaluation.study import (
    ROW_FIELDS,
    TIMING_FIELDS,
    Family,
    SerialExecutor,
    choose,
    cross_validate,
    leave_one_trace_out,
    load_study,
    load_traces,
    plan_tasks,
    run_study,
    shortfall,
    split_counts,
)
from couch_sim.evaluation.study_executors import DaskExecutor
from couch_sim.evaluation.study_report import OUTPUTS
from couch_sim.plant.parameters import default_parameters
from couch_sim.plant.trajectory import TrajectoryGenerator

KIM = Path(__file__).resolve().parents[2] / 'data' / 'traces' / 'kim'
THREE = ('lateral', 'longitudinal', 'vertical')
HEAD_S = 15.0


def write(path: Path, text: str) -> Path:
    path.write_text(textwrap.dedent(text))
    return path


def study_text(traces: str = f'{{path: {KIM}, format: kim, glob: "LiverTraj_*.txt"}}',
               extra: str = '') -> str:
    return textwrap.dedent(f'''\
        traces:
          - {traces}
        defaults:
          directions: [lateral, longitudinal, vertical]
        settings:
          hold_latency_0.2: {{predict: false, latency_s: 0.2}}
          velocity:
            predictor: velocity
            grid: {{predictor_options.window_s: [0.3, 0.6]}}
        references: [oracle, ideal]
        targets: {{velocity: 1.0}}
        ''') + textwrap.dedent(extra)


# ---------------------------------------------------------------- the study file


def test_a_study_file_loads_with_its_grid_defaults_and_targets(tmp_path: Path) -> None:
    study = load_study(write(tmp_path / 's.yaml', study_text()))
    assert [t.name for t in study.traces][:2] == ['LiverTraj_BaselineWanderWithCardiac70s_robot',
                                                 'LiverTraj_BreathHold1_robot']
    assert len(study.traces) == 6 and all(t.format == 'kim' for t in study.traces)
    assert [s.name for s in study.settings] == [
        'hold_latency_0.2', 'velocity[window_s=0.3]', 'velocity[window_s=0.6]']
    hold, fine, _ = study.settings
    assert hold.setting == TrackingSetting(latency_s=0.2, predict=False, directions=THREE)
    assert fine.setting.predictor == 'velocity' and fine.setting.directions == THREE
    assert dict(fine.setting.predictor_options) == {'window_s': 0.3}
    assert fine.base == 'velocity' and dict(fine.grid) == {'predictor_options.window_s': 0.3}
    assert study.references == ('oracle', 'ideal')
    assert study.reference_names() == ['oracle', 'ideal']
    assert dict(study.targets) == {'velocity[window_s=0.3]': 1.0, 'velocity[window_s=0.6]': 1.0}
    assert study.families == ()
    assert study.default_families() == [Family('velocity', ('predictor_options.window_s',))]


def test_grids_expand_into_the_cartesian_product_with_readable_names(tmp_path: Path) -> None:
    study = load_study(write(tmp_path / 's.yaml', f'''\
        traces: [{{path: {KIM / 'LiverTraj_LargeSI70s_robot.txt'}, format: kim}}]
        settings:
          pattern:
            predictor: pattern
            predictor_options: {{taps: 8}}
            grid:
              latency_s: [0, 0.2]
              predictor_options.neighbours: [10, 30]
          paper:
            predict: false
            grid: {{directions: [[longitudinal, vertical], [lateral, longitudinal, vertical]]}}
        cross_validation:
          pattern: {{per_latency: true}}
        '''))
    names = [s.name for s in study.settings]
    assert names == ['pattern[latency_s=0,neighbours=10]', 'pattern[latency_s=0,neighbours=30]',
                     'pattern[latency_s=0.2,neighbours=10]', 'pattern[latency_s=0.2,neighbours=30]',
                     'paper[directions=longitudinal+vertical]',
                     'paper[directions=lateral+longitudinal+vertical]']
    member = study.setting('pattern[latency_s=0.2,neighbours=10]').setting
    assert member.latency_s == 0.2 and dict(member.predictor_options) == {'taps': 8, 'neighbours': 10}
    assert study.families == (Family('pattern', ('predictor_options.neighbours',), True),)
    # Two sets of directions: a pair of references for each.
    assert study.reference_names() == [
        'oracle[longitudinal+vertical]', 'oracle[lateral+longitudinal+vertical]',
        'ideal[longitudinal+vertical]', 'ideal[lateral+longitudinal+vertical]']


GOOD_TRACES = f'traces: [{{path: {KIM}, format: kim, glob: "LiverTraj_*.txt"}}]\n'
GOOD_SETTINGS = 'settings: {hold: {predict: false}}\n'

#: (study file, the error's text): every check of load_study.
BAD_STUDIES = {
    'not yaml': ('traces: [\n', 'not valid YAML'),
    'not a mapping': ('- 1\n', 'expected a mapping'),
    'unknown top key': (GOOD_TRACES + GOOD_SETTINGS + 'setings: {}\n', 'setings: unknown key'),
    'no traces': (GOOD_SETTINGS, 'traces: missing'),
    'no settings': (GOOD_TRACES, 'settings: missing'),
    'empty settings': (GOOD_TRACES + 'settings: {}\n', 'settings: no setting'),
    'traces not a list': ('traces: here\n' + GOOD_SETTINGS, 'traces: expected a non-empty list'),
    'unknown trace key': (f'traces: [{{path: {KIM}, format: kim, pattern: x}}]\n' + GOOD_SETTINGS,
                          r'traces\[0\].pattern: unknown key'),
    'no format': (f'traces: [{{path: {KIM}}}]\n' + GOOD_SETTINGS, r'traces\[0\]: format is missing'),
    'unknown format': (f'traces: [{{path: {KIM}, format: mat}}]\n' + GOOD_SETTINGS,
                       "unknown format 'mat'; known: kim, extmarker, csv, bag"),
    'missing folder': ('traces: [{path: nowhere, format: kim}]\n' + GOOD_SETTINGS,
                       r'traces\[0\].path: no such file or folder: .*nowhere'),
    'empty trace set': (f'traces: [{{path: {KIM}, format: kim, glob: "*.nothing"}}]\n'
                        + GOOD_SETTINGS, r"no kim trace in .*kim \(pattern '\*.nothing'\)"),
    'glob on a file': (f'traces: [{{path: {KIM / "LiverTraj_LargeSI70s_robot.txt"}, format: kim, '
                       'glob: "*"}]\n' + GOOD_SETTINGS, 'is a file; a glob needs a folder'),
    'twice the same name': (f'traces: [{{path: {KIM / "LiverTraj_LargeSI70s_robot.txt"}, '
                            f'format: kim}}, {{path: {KIM / "LiverTraj_LargeSI70s_robot.txt"}, '
                            'format: csv}]\n' + GOOD_SETTINGS, ''),  # the same file: kept once
    'unknown setting key': (GOOD_TRACES + 'settings: {a: {latency: 0.2}}\n',
                            r'settings.a.latency: unknown key; known: .*latency_s'),
    'unknown predictor': (GOOD_TRACES + 'settings: {a: {predictor: crystal_ball}}\n',
                          "settings.a.predictor: unknown predictor 'crystal_ball'"),
    'unknown predictor option': (GOOD_TRACES + 'settings: {a: {predictor: ridge, '
                                 'predictor_options: {tap: 3}}}\n',
                                 "settings.a: predictor 'ridge': .*tap"),
    'negative latency': (GOOD_TRACES + 'settings: {a: {latency_s: -0.1}}\n',
                         'settings.a: latency must be a finite number of seconds >= 0, got -0.1'),
    'latency as text': (GOOD_TRACES + 'settings: {a: {latency_s: soon}}\n',
                        "settings.a.latency_s: expected a number, got 'soon'"),
    'latency nan': (GOOD_TRACES + 'settings: {a: {latency_s: .nan}}\n', 'latency must be'),
    'imaging rate 0': (GOOD_TRACES + 'settings: {a: {imaging_rate_hz: 0}}\n',
                       'imaging rate must be > 0 Hz'),
    'predict as text': (GOOD_TRACES + 'settings: {a: {predict: "no"}}\n',
                        "settings.a.predict: expected true or false, got 'no'"),
    'unknown direction': (GOOD_TRACES + 'settings: {a: {directions: [up]}}\n',
                          r"settings.a: unknown tracking direction\(s\) \['up'\]"),
    'directions as text': (GOOD_TRACES + 'settings: {a: {directions: vertical}}\n',
                           "settings.a.directions: expected a list, got 'vertical'"),
    'lead fraction': (GOOD_TRACES + 'settings: {a: {lead_fraction: 3}}\n', 'lead fraction 3.0'),
    'unknown default': (GOOD_TRACES + GOOD_SETTINGS + 'defaults: {latency: 1}\n',
                        'defaults.latency: unknown key'),
    'grid not a list': (GOOD_TRACES + 'settings: {a: {grid: {latency_s: 0.2}}}\n',
                        'settings.a.grid.latency_s: expected a non-empty list of values'),
    'grid empty list': (GOOD_TRACES + 'settings: {a: {grid: {latency_s: []}}}\n',
                        'expected a non-empty list'),
    'grid unknown key': (GOOD_TRACES + 'settings: {a: {grid: {latency: [0]}}}\n',
                         'settings.a.grid.latency: unknown key; a grid varies a setting field'),
    'grid no option name': (GOOD_TRACES + 'settings: {a: {grid: {predictor_options.: [1]}}}\n',
                            'no option name'),
    'grid key set twice': (GOOD_TRACES + 'settings: {a: {latency_s: 0, grid: {latency_s: [0]}}}\n',
                           'latency_s is set in settings.a as well'),
    'grid option set twice': (GOOD_TRACES + 'settings: {a: {predictor: ridge, predictor_options: '
                              '{taps: 3}, grid: {predictor_options.taps: [4]}}}\n',
                              'predictor option taps is set in settings.a.predictor_options'),
    'bad value in a grid': (GOOD_TRACES + 'settings: {a: {grid: {latency_s: [0, -1]}}}\n',
                            r'settings.a\[latency_s=-1\]: latency must be'),
    'a setting named twice': (GOOD_TRACES + 'settings: {"a[latency_s=0]": {}, a: {grid: '
                              '{latency_s: [0]}}}\n', r'a second setting named a\[latency_s=0\]'),
    'a setting named as a reference': (GOOD_TRACES + 'settings: {oracle: {}}\n',
                                       'oracle is the name of a reference'),
    'unknown reference': (GOOD_TRACES + GOOD_SETTINGS + 'references: [oracle, god]\n',
                          'references: expected a list of oracle, ideal'),
    'target of no setting': (GOOD_TRACES + GOOD_SETTINGS + 'targets: {holdd: 0.5}\n',
                             'targets.holdd: no such setting'),
    'target above 1': (GOOD_TRACES + GOOD_SETTINGS + 'targets: {hold: 80}\n',
                       r'targets.hold: expected a median reduction <= 1 \(0.8 for 80 %\)'),
    'cv of no setting': (GOOD_TRACES + GOOD_SETTINGS + 'cross_validation: {pattern: {}}\n',
                         'cross_validation.pattern: no such setting'),
    'cv of no grid': (GOOD_TRACES + GOOD_SETTINGS + 'cross_validation: {hold: {}}\n',
                      'cross_validation.hold: not a grid'),
    'cv unknown key': (GOOD_TRACES + 'settings: {a: {predictor: ridge, grid: '
                       '{predictor_options.taps: [4, 8]}}}\ncross_validation: {a: {shared: true}}\n',
                       'cross_validation.a.shared: unknown key; known: tune, per_latency'),
    'cv tunes no grid key': (GOOD_TRACES + 'settings: {a: {predictor: ridge, grid: '
                             '{predictor_options.taps: [4, 8]}}}\n'
                             'cross_validation: {a: {tune: [latency]}}\n',
                             r"cross_validation.a.tune: expected a non-empty list of the grid's keys"),
    'cv per latency as text': (GOOD_TRACES + 'settings: {a: {predictor: ridge, grid: '
                               '{predictor_options.taps: [4, 8]}}}\n'
                               'cross_validation: {a: {per_latency: "yes"}}\n',
                               'per_latency: expected true or false'),
    'missing plant parameters': (GOOD_TRACES + GOOD_SETTINGS + 'plant_params: none.yaml\n',
                                 'plant_params: cannot read plant parameters'),
    'control period': (GOOD_TRACES + GOOD_SETTINGS + 'control_period_s: 0\n',
                       r'control_period_s: expected seconds in \(0, 1\]'),
}


@pytest.mark.parametrize('name', list(BAD_STUDIES))
def test_every_bad_study_file_is_refused_with_the_file_and_the_key(name: str, tmp_path: Path) -> None:
    text, message = BAD_STUDIES[name]
    path = write(tmp_path / 'bad.yaml', text)
    if not message:
        assert len(load_study(path).traces) == 1
        return
    with pytest.raises(StudyError, match=message) as caught:
        load_study(path)
    assert str(caught.value).startswith(str(path))
    assert isinstance(caught.value, SimError) and isinstance(caught.value, ValueError)


def test_a_missing_study_file_and_two_traces_of_one_name_are_refused(tmp_path: Path) -> None:
    with pytest.raises(StudyError, match='cannot read the study file'):
        load_study(tmp_path / 'none.yaml')
    for folder in ('a', 'b'):
        (tmp_path / folder).mkdir()
        (tmp_path / folder / 'same.csv').write_text('time_s,x_m,y_m,z_m\n0,0,0,0\n1,0,0,0\n')
    path = write(tmp_path / 's.yaml', 'traces: [{path: a, format: csv}, {path: b, format: csv}]\n'
                 + GOOD_SETTINGS)
    with pytest.raises(StudyError, match=r'traces\[1\]: two traces named same'):
        load_study(path)


def test_trace_limit_and_duration_are_checked(tmp_path: Path) -> None:
    study = load_study(write(tmp_path / 's.yaml', study_text()))
    with pytest.raises(StudyError, match='trace limit must be >= 1'):
        load_traces(study, limit=0)
    with pytest.raises(StudyError, match='duration must be > 0 s'):
        load_traces(study, duration_s=0.0)
    traces = load_traces(study, limit=2, duration_s=5.0)
    assert [t.duration_s for _, t in traces] == pytest.approx([5.0, 5.0], abs=0.2)


# ---------------------------------------------------------------- references


def test_the_compiled_follow_loop_is_the_step_by_step_generator() -> None:
    rng = np.random.default_rng(7)
    references = np.cumsum(rng.normal(scale=2e-4, size=(3000, 3)), axis=0)
    references[1000:1200] += 0.01  # a step: the limits bite
    stepped = TrajectoryGenerator([0.02, 0.03, 0.01], [0.07, 0.1, 0.05], 1e-3, (3,))
    followed = TrajectoryGenerator([0.02, 0.03, 0.01], [0.07, 0.1, 0.05], 1e-3, (3,))
    by_step = np.array([stepped.step(r).copy() for r in references])
    at_once = followed.follow(references)
    assert np.max(np.abs(at_once - by_step)) <= 1e-12
    assert np.max(np.abs(followed.velocity - stepped.velocity)) <= 1e-12
    with pytest.raises(ValueError, match=r'references of shape \(steps, 3\) expected'):
        followed.follow(np.zeros((4, 2)))


def test_the_ideal_couch_follows_a_trace_within_its_limits_exactly() -> None:
    speed, accel = cartesian_limits(default_parameters('hexapod'))
    assert speed == pytest.approx([0.02009] * 3) and accel == pytest.approx([0.07293] * 3)
    t = np.arange(0.0, 30.0, 0.2)
    # 5 mm peak to peak in 4 s from rest: at most 3.9 mm/s and 6.2 mm/s², within the limits.
    breathing = 0.0025 * (1.0 - np.cos(2 * np.pi * t / 4.0))
    trace = Trace('within', t, np.column_stack([0.3 * breathing, breathing, 0.5 * breathing]))
    result = ideal_couch(trace, THREE, speed, accel)
    assert result.reduction > 0.999
    # Untracked directions stay where they were.
    two = ideal_couch(trace, ('longitudinal', 'vertical'), speed, accel)
    assert np.all(two.couch_m[:, 0] == 0.0)
    assert two.e_rms_tracking_mm == pytest.approx(1e3 * np.sqrt(np.mean((0.3 * breathing) ** 2)),
                                                  rel=1e-3)
    # 40 mm at 0.5 Hz needs 63 mm/s: the limits show.
    fast = Trace('fast', t, np.column_stack([np.zeros_like(t), 0.02 * np.sin(np.pi * t),
                                             np.zeros_like(t)]))
    assert ideal_couch(fast, THREE, speed, accel).reduction < 0.8


def test_the_ideal_couch_refuses_a_bad_step_and_direction() -> None:
    trace = Trace('t', np.array([0.0, 1.0]), np.zeros((2, 3)))
    with pytest.raises(SimError, match='ideal couch step must be > 0 s'):
        ideal_couch(trace, THREE, np.ones(3), np.ones(3), step_s=0.0)
    with pytest.raises(ValueError, match='unknown tracking direction'):
        ideal_couch(trace, ('up',), np.ones(3), np.ones(3))


def test_the_oracle_returns_the_true_position_at_the_time_asked() -> None:
    t = np.arange(0.0, 10.0, 0.2) + 3.0  # a trace that does not start at 0
    position = np.column_stack([t, 2 * t, -t]) * 1e-3
    oracle = OraclePredictor(Trace('t', t, position))
    assert oracle.last_time_s is None
    oracle.update(0.0, np.zeros(3))
    assert oracle.last_time_s == 0.0
    # The loop's times start at the first sample: 1.1 s into the trace is 4.1 s on its clock.
    assert oracle.predict(1.1) == pytest.approx([4.1e-3, 8.2e-3, -4.1e-3])


def test_cartesian_limits_of_the_serial_models_are_their_first_three_joints() -> None:
    params = default_parameters('pps')
    speed, accel = cartesian_limits(params)
    assert list(speed) == list(params.speed_limit[:3]) and list(accel) == list(params.accel_limit[:3])


# ---------------------------------------------------------------- the plan


def test_a_long_trace_is_split_only_when_that_shortens_the_run() -> None:
    # The six liver traces (s) and ten loops on two workers: the 20-minute trace alone is
    # about as long as the five others together, so nothing is split.
    assert split_counts([202, 202, 202, 355, 202, 1200], 10, 2) == [1] * 6
    assert split_counts([202, 202, 202, 355, 202, 1200], 10, 4) == [1, 1, 1, 1, 1, 2]
    assert split_counts([20, 20, 20], 10, 2) == [2, 2, 2]
    assert split_counts([1200], 10, 2) == [2]
    assert split_counts([1200], 1, 8) == [1]
    assert split_counts([], 3, 2) == []


def test_tasks_cover_every_setting_and_reference_once_longest_first(tmp_path: Path) -> None:
    study = load_study(write(tmp_path / 's.yaml', study_text()))
    traces = load_traces(study, limit=3, duration_s=5.0)
    long_one = (traces[0][0], traces[0][1])
    traces = [long_one, *[(f, t.head(2.0)) for f, t in traces[1:]]]
    tasks = plan_tasks(study, traces, workers=4)
    assert [t.index for t in tasks] == list(range(len(tasks)))
    assert tasks[0].trace.name == long_one[1].name and len(tasks) > 3
    assert all(a.cost >= b.cost for a, b in zip(tasks, tasks[1:]))
    covered = sorted((t.trace.name, n) for t in tasks
                     for n, *_ in [*t.settings, *t.oracles, *t.ideals])
    expected = sorted((f.name, n) for f, _ in traces
                      for n in [*(s.name for s in study.settings), *study.reference_names()])
    assert covered == expected


# ---------------------------------------------------------------- cross-validation


def test_ties_go_to_the_first_candidate() -> None:
    table = {'A': {'t1': 0.9, 't2': 0.9, 't3': 0.1, 't4': 0.1},
             'B': {'t1': 0.5, 't2': 0.5, 't3': 0.5, 't4': 0.5}}
    assert choose(table, [['A'], ['B']], ['t1', 't2', 't3', 't4']) == 0  # medians 0.5 and 0.5
    assert choose(table, [['B'], ['A']], ['t1', 't2', 't3', 't4']) == 0


def test_leave_one_trace_out_chooses_on_the_others_only() -> None:
    traces = ['t1', 't2', 't3', 't4']
    table = {'A': {'t1': 0.9, 't2': 0.2, 't3': 0.6, 't4': 0.2},  # median 0.4
             'B': {'t1': 0.5, 't2': 0.5, 't3': 0.5, 't4': 0.5}}  # median 0.5
    result = leave_one_trace_out(table, [['A'], ['B']], traces)
    by_trace = {t: (i, held) for t, i, held in result.per_trace}
    # Without t1 (where A is best), A's median is 0.2: B is chosen and scored on t1.
    assert by_trace['t1'] == (1, (0.5,))
    # Without t2, A's median is 0.6: A is chosen and scored on t2, where it is poor.
    assert by_trace['t2'] == (0, (0.2,))
    assert by_trace['t3'] == (1, (0.5,)) and by_trace['t4'] == (0, (0.2,))
    assert result.loto_median == (pytest.approx(0.35),)
    assert result.chosen_on_all == 1 and result.full_set_median == (0.5,)


def test_leave_one_trace_out_needs_two_traces_and_matching_candidates() -> None:
    table = {'A': {'t1': 0.5, 't2': 0.5}, 'B': {'t1': 0.5, 't2': 0.5}}
    with pytest.raises(StudyError, match='at least two traces, got 1'):
        leave_one_trace_out(table, [['A'], ['B']], ['t1'])
    with pytest.raises(StudyError, match='candidates with the same conditions'):
        leave_one_trace_out(table, [['A'], ['A', 'B']], ['t1', 't2'])


def _cv_study(tmp_path: Path, per_latency: bool) -> Any:
    return load_study(write(tmp_path / 'cv.yaml', f'''\
        {GOOD_TRACES}
        settings:
          ridge:
            predictor: ridge
            grid: {{latency_s: [0, 0.2], predictor_options.taps: [8, 16]}}
        cross_validation:
          ridge: {{per_latency: {str(per_latency).lower()}}}
        '''))


def _cv_table(traces: list[str]) -> dict[str, dict[str, float]]:
    # taps=8 is a little better at latency 0, taps=16 much better at 0.2.
    base = {'ridge[latency_s=0,taps=8]': 0.82, 'ridge[latency_s=0,taps=16]': 0.80,
            'ridge[latency_s=0.2,taps=8]': 0.50, 'ridge[latency_s=0.2,taps=16]': 0.70}
    return {name: {t: value + 0.01 * k for k, t in enumerate(traces)}
            for name, value in base.items()}


def test_a_shared_choice_maximizes_the_mean_over_latencies(tmp_path: Path) -> None:
    study = _cv_study(tmp_path, per_latency=False)
    traces = ['a', 'b', 'c']
    report = cross_validate(study, study.families[0], _cv_table(traces), traces)
    assert report['tune'] == ['predictor_options.taps'] and not report['per_latency']
    (group,) = report['groups']
    assert group['conditions'] == ['latency_s=0', 'latency_s=0.2']
    assert group['candidates'] == ['taps=8', 'taps=16']
    assert group['chosen_on_all'] == 'taps=16'
    assert group['chosen_settings'] == ['ridge[latency_s=0,taps=16]', 'ridge[latency_s=0.2,taps=16]']
    assert group['full_set_median'] == pytest.approx({'latency_s=0': 0.81, 'latency_s=0.2': 0.71})
    assert [p['chosen'] for p in group['per_trace']] == ['taps=16'] * 3
    assert group['per_trace'][0]['held_out_reduction'] == pytest.approx(
        {'latency_s=0': 0.80, 'latency_s=0.2': 0.70})
    assert group['loto_median'] == pytest.approx({'latency_s=0': 0.81, 'latency_s=0.2': 0.71})


def test_a_choice_per_latency_tunes_each_on_its_own(tmp_path: Path) -> None:
    study = _cv_study(tmp_path, per_latency=True)
    traces = ['a', 'b', 'c']
    report = cross_validate(study, study.families[0], _cv_table(traces), traces)
    assert [g['conditions'] for g in report['groups']] == [['latency_s=0'], ['latency_s=0.2']]
    assert [g['chosen_on_all'] for g in report['groups']] == ['taps=8', 'taps=16']
    assert report['groups'][0]['loto_median'] == pytest.approx({'latency_s=0': 0.83})


def test_a_floor_keeps_only_the_choices_never_far_below_it() -> None:
    traces = ['t1', 't2', 't3']
    table = {'A': {'t1': 0.90, 't2': 0.90, 't3': 0.40},  # best median, 10 points below F on t3
             'B': {'t1': 0.80, 't2': 0.80, 't3': 0.495},  # 0.5 points below F at worst
             'F': {'t1': 0.60, 't2': 0.60, 't3': 0.50}}
    assert shortfall(table, ['A'], ['F'], traces) == pytest.approx(0.10)
    assert shortfall(table, ['B'], ['F'], traces) == pytest.approx(0.005)
    assert choose(table, [['A'], ['B']], traces) == 0
    assert choose(table, [['A'], ['B']], traces, floor=['F'], margin=0.01) == 1
    # Where no choice keeps within the margin, the one that falls least below wins.
    assert choose(table, [['A'], ['B']], traces, floor=['F'], margin=0.0) == 1
    assert choose(table, [['A']], traces, floor=['F'], margin=0.0) == 0
    # Left out, t3 is not seen: A is chosen on t1 and t2, and scored on t3.
    result = leave_one_trace_out(table, [['A'], ['B']], traces, floor=['F'], margin=0.01)
    assert [i for _, i, _ in result.per_trace] == [1, 1, 0]
    assert result.chosen_on_all == 1


def test_a_floor_in_the_study_file_is_checked_and_reported(tmp_path: Path) -> None:
    body = f'''\
        {GOOD_TRACES}
        settings:
          ridge:
            predictor: ridge
            grid: {{latency_s: [0, 0.2], predictor_options.taps: [8, 16]}}
          hold:
            predict: false
            grid: {{latency_s: [0, 0.2]}}
        '''.rstrip(' ')
    study = load_study(write(tmp_path / 'cv.yaml', body + '''\
        cross_validation:
          ridge: {never_worse_than: hold, margin: 0.02}
        '''))
    (family,) = study.families
    assert family.never_worse_than == 'hold' and family.margin == 0.02
    traces = ['a', 'b', 'c']
    table = _cv_table(traces)
    # taps=16 is best on average but 15 points below holding at latency 0 on trace b.
    table['hold[latency_s=0]'] = {'a': 0.7, 'b': 0.96, 'c': 0.7}
    table['hold[latency_s=0.2]'] = {'a': 0.4, 'b': 0.4, 'c': 0.4}
    report = cross_validate(study, family, table, traces)
    (group,) = report['groups']
    assert report['never_worse_than'] == 'hold' and report['margin'] == 0.02
    # On all three neither keeps within 2 points of holding on b: taps=8 falls least (13).
    assert group['chosen_on_all'] == 'taps=8'
    by_trace = {p['trace']: p for p in group['per_trace']}
    assert by_trace['b']['chosen'] == 'taps=16'  # b left out: its shortfall is unseen
    assert by_trace['b']['held_out_above_floor']['latency_s=0'] == pytest.approx(0.81 - 0.96)
    for bad, message in [('{never_worse_than: nothing}', 'no such setting'),
                         ('{never_worse_than: hold, margin: -1}', 'fraction >= 0'),
                         ('{never_worse_than: hold, margin: .nan}', 'fraction >= 0')]:
        with pytest.raises(StudyError, match=message):
            load_study(write(tmp_path / 'bad.yaml', body + f'''\
        cross_validation:
          ridge: {bad}
        '''))


# ---------------------------------------------------------------- runs and outputs


def _without_timing(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in row.items() if k not in TIMING_FIELDS} for row in rows]


@pytest.fixture(scope='module')
def study_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, Path, int]]:
    """couch_study on two 15 s heads, three settings (a grid of two), both references, a
    target that cannot be met, with --check-targets and --cross-validate: (study, out,
    exit status)."""
    folder = tmp_path_factory.mktemp('study')
    path = write(folder / 'study.yaml', study_text())
    out = folder / 'out'
    code = study_cli.main([str(path), '--out', str(out), '--jobs', '1', '--traces-limit', '2',
                           '--duration-s', str(HEAD_S), '--check-targets', '--cross-validate',
                           '--quiet'])
    yield path, out, code


def test_the_outputs_hold_a_row_per_trace_and_setting_or_reference(
        study_run: tuple[Path, Path, int]) -> None:
    _, out, code = study_run
    assert code == 1  # the target of 100 % is not met, and --check-targets was given
    assert sorted(p.name for p in out.iterdir()) == sorted(OUTPUTS)
    rows = json.loads((out / 'rows.json').read_text())
    assert len(rows) == 2 * (3 + 2)  # traces × (settings + references)
    assert [r['setting'] for r in rows[:5]] == ['hold_latency_0.2', 'velocity[window_s=0.3]',
                                               'velocity[window_s=0.6]', 'oracle', 'ideal']
    assert [r['kind'] for r in rows[:5]] == ['setting'] * 3 + ['oracle', 'ideal']
    with open(out / 'rows.csv', newline='') as f:
        table = list(csv.DictReader(f))
    assert list(table[0]) == list(ROW_FIELDS) and len(table) == len(rows)
    assert table[1]['predictor_options'] == '{"window_s": 0.3}'
    assert table[1]['directions'] == 'lateral longitudinal vertical'
    assert float(table[1]['reduction']) == rows[1]['reduction']  # full precision
    for row in rows:
        assert row['duration_s'] == pytest.approx(HEAD_S, abs=0.2)
        assert row['real_time_factor'] > 0.0
        assert row['fraction_of_oracle'] == pytest.approx(row['reduction'] / rows[
            [r['setting'] for r in rows].index('oracle') + (5 if row['trace'] != rows[0]['trace']
                                                            else 0)]['reduction'])
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['traces'] == [rows[0]['trace'], rows[5]['trace']]
    assert summary['rows'] == 10 and summary['targets_met'] is False
    velocity = summary['settings']['velocity[window_s=0.3]']
    assert velocity['target'] == 1.0 and velocity['met'] is False
    assert velocity['median_reduction'] == pytest.approx(np.median(
        [r['reduction'] for r in rows if r['setting'] == 'velocity[window_s=0.3]']))
    assert len(velocity['per_trace']) == 2 and velocity['options']['predictor'] == 'velocity'
    assert set(summary['references']) == {'oracle', 'ideal'}
    cv = summary['cross_validation']['velocity']
    assert cv['groups'][0]['candidates'] == ['window_s=0.3', 'window_s=0.6']
    assert len(cv['groups'][0]['per_trace']) == 2
    assert summary['cores'] >= 1 and summary['wall_s'] > 0.0
    md = (out / 'summary.md').read_text()
    assert '| velocity[window_s=0.3] |' in md and 'Cross-validation of `velocity`' in md
    assert (out / 'summary.png').read_bytes()[:4] == b'\x89PNG'


def test_the_oracle_does_at_least_as_well_as_holding_the_last_sample(
        study_run: tuple[Path, Path, int]) -> None:
    rows = json.loads((study_run[1] / 'rows.json').read_text())
    for trace in {r['trace'] for r in rows}:
        by = {r['setting']: r for r in rows if r['trace'] == trace}
        assert by['oracle']['reduction'] >= by['hold_latency_0.2']['reduction'] + 0.1
        assert by['oracle']['lead_fraction'] == 1.0 and by['oracle']['predictor'] == 'oracle'
        assert by['ideal']['reduction'] > 0.5


def test_local_processes_and_a_dask_cluster_give_the_same_rows(
        study_run: tuple[Path, Path, int], tmp_path: Path) -> None:
    """The serial run of the fixture, couch_study on two local processes (its own process,
    so that multiprocessing's resource tracker ends with it) and a Dask LocalCluster."""
    from distributed import LocalCluster

    path, out, _ = study_run
    serial = json.loads((out / 'rows.json').read_text())
    local = subprocess.Popen(
        [find_executable('couch_sim', 'couch_study'), str(path), '--out', str(tmp_path / 'local'),
         '--jobs', '2', '--traces-limit', '2', '--duration-s', str(HEAD_S), '--cross-validate',
         '--quiet'], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        study = load_study(path)
        traces = load_traces(study, limit=2, duration_s=HEAD_S)
        with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                          dashboard_address=None) as cluster:
            executor = DaskExecutor(cluster.scheduler_address)
            try:
                dask = run_study(study, traces, executor)
            finally:
                executor.close()
    finally:
        _, err = local.communicate(timeout=300)
    assert local.returncode == 0, err
    assert dask.executor.startswith('dask inproc://') and dask.workers == 1
    assert _without_timing(dask.rows) == _without_timing(serial)
    assert json.loads((tmp_path / 'local' / 'summary.json').read_text())['executor'] == \
        'local processes (2)'
    assert _without_timing(json.loads((tmp_path / 'local' / 'rows.json').read_text())) == \
        _without_timing(serial)


def test_a_quick_run_exits_0_and_bad_input_exits_2(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    quick = write(tmp_path / 'quick.yaml', f'''\
        traces: [{{path: {KIM / 'LiverTraj_LargeSI70s_robot.txt'}, format: kim}}]
        settings: {{hold: {{predict: false}}}}
        references: []
        ''')
    assert study_cli.main([str(quick), '--out', str(tmp_path / 'q'), '--jobs', '1',
                           '--duration-s', '3', '--check-targets']) == 0
    printed = capsys.readouterr().out
    assert 'couch_study: 1 traces, 1 rows' in printed and 'hold' in printed
    assert len(json.loads((tmp_path / 'q' / 'rows.json').read_text())) == 1
    bad = write(tmp_path / 'bad.yaml', GOOD_TRACES + GOOD_SETTINGS + 'setings: {}\n')
    assert study_cli.main([str(bad), '--out', str(tmp_path / 'b')]) == 2
    err = capsys.readouterr().err
    assert err.startswith('couch_study: ') and 'setings: unknown key' in err
    assert err.count('\n') == 1 and not (tmp_path / 'b').exists()
    # --cross-validate with nothing to tune; a trace that cannot be read.
    assert study_cli.main([str(quick), '--out', str(tmp_path / 'c'), '--cross-validate']) == 2
    assert 'no setting has a grid over hyper-parameters' in capsys.readouterr().err
    (tmp_path / 'broken.txt').write_text('0 1 2\n')
    broken = write(tmp_path / 'broken.yaml', 'traces: [{path: broken.txt, format: kim}]\n'
                   + GOOD_SETTINGS)
    assert study_cli.main([str(broken), '--out', str(tmp_path / 'd')]) == 2
    assert 'broken.txt:1: expected 7 columns' in capsys.readouterr().err
    for args in (['--jobs', '0'], ['--duration-s', '-1'], ['--jobs', '2', '--scheduler', 'x']):
        with pytest.raises(SystemExit) as caught:
            study_cli.main([str(quick), '--out', str(tmp_path / 'e'), *args])
        assert caught.value.code == 2


def test_cross_validation_needs_two_traces(tmp_path: Path) -> None:
    study = _cv_study(tmp_path, per_latency=False)
    traces = load_traces(study, limit=1, duration_s=1.0)
    with pytest.raises(StudyError, match='at least two traces'):
        run_study(study, traces, SerialExecutor())
