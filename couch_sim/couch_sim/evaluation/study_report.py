"""The outputs of a study (``couch_study --out DIR``): rows.csv, rows.json, summary.json,
summary.md and summary.png, from a :class:`~couch_sim.evaluation.study.StudyRun` and its
summary. No ROS; matplotlib (Agg) only for the plot."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from couch_sim.evaluation.study import ROW_FIELDS, StudyRun

OUTPUTS = ('rows.csv', 'rows.json', 'summary.json', 'summary.md', 'summary.png')


def _json_safe(value: Any) -> Any:
    """NaN and infinities as null (JSON has neither)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def _csv_cell(value: Any) -> str:
    if value is None:
        return ''
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, list | tuple):
        return ' '.join(_csv_cell(v) for v in value)
    if isinstance(value, dict):
        return json.dumps(value, sort_keys=True)
    return str(value)


def write_rows_csv(rows: Sequence[dict[str, Any]], path: Path) -> None:
    """One line per row; lists space-separated, predictor options as JSON, None empty."""
    with open(path, 'w', newline='', encoding='utf-8') as f:
        writer = csv.writer(f)
        writer.writerow(ROW_FIELDS)
        for row in rows:
            writer.writerow([_csv_cell(row.get(k)) for k in ROW_FIELDS])


def json_text(value: Any) -> str:
    """``value`` as indented JSON, NaN and infinities as null."""
    return json.dumps(_json_safe(value), indent=2)


def write_json(value: Any, path: Path) -> None:
    path.write_text(json_text(value) + '\n', encoding='utf-8')


def _pct(value: float | None, digits: int = 1) -> str:
    return '—' if value is None else f'{100.0 * value:.{digits}f} %'


def _points(value: float | None) -> str:
    """A difference of reductions in percentage points, signed."""
    return '—' if value is None else f'{100.0 * value:+.2f}'


def _num(value: float | None) -> str:
    return '—' if value is None else f'{value:.3g}'


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    lines += ['| ' + ' | '.join(r) + ' |' for r in rows]
    return lines


def summary_markdown(summary: dict[str, Any]) -> str:
    """The summary as markdown: per setting, per trace, cross-validation."""
    settings: dict[str, Any] = summary['settings']
    references: dict[str, Any] = summary['references']
    columns = [*settings, *references]
    lines = [f'Study `{Path(summary["study"]).name}`: {len(summary["traces"])} traces, '
             f'{len(settings)} settings and {len(references)} references, {summary["rows"]} '
             f'rows in {summary["wall_s"]:.0f} s ({summary["executor"]}, '
             f'{summary["tasks"]} tasks).', '']
    rows = []
    for name, entry in settings.items():
        target = entry['target']
        verdict = '' if target is None else \
            f'≥ {_pct(target, 0)}: {"met" if entry["met"] else "not met"}'
        rows.append([name, _pct(entry['median_reduction']), _pct(entry['mean_reduction']),
                     _pct(entry['min_reduction']), _pct(entry['median_fraction_of_oracle'], 0),
                     _pct(entry['median_fraction_of_ideal'], 0), verdict])
    for name, entry in references.items():
        rows.append([f'*{name}*', _pct(entry['median_reduction']),
                     _pct(entry['mean_reduction']), _pct(entry['min_reduction']), '', '', ''])
    lines += _table(['setting', 'median reduction', 'mean', 'min', 'of oracle', 'of ideal',
                     'target'], rows)
    lines += ['', 'Reduction of e_RMS per trace (columns below):', '']
    by_trace: dict[str, dict[str, dict[str, Any]]] = {t: {} for t in summary['traces']}
    for name in columns:
        entry = settings.get(name) or references[name]
        for cell in entry['per_trace']:
            by_trace.setdefault(cell['trace'], {})[name] = cell
    trace_rows = []
    for trace, cells in by_trace.items():
        static = next((c['e_rms_static_mm'] for c in cells.values()), None)
        trace_rows.append([trace, _num(static)] +
                          [_pct(cells[n]['reduction'], 0) if n in cells else '—' for n in columns])
    trace_rows.append(['**median**', ''] + [
        f'**{_pct((settings.get(n) or references[n])["median_reduction"])}**' for n in columns])
    lines += _table(['trace', 'static e_RMS, mm', *[f'[{i + 1}]' for i in range(len(columns))]],
                    trace_rows)
    lines.append('')
    lines += [f'- [{i + 1}] {name}' + (' (reference)' if name in references else '')
              for i, name in enumerate(columns)]
    cv = summary.get('cross_validation') or {}
    for base, report in cv.items():
        how = 'per latency' if report['per_latency'] else 'shared across latencies'
        floor = report.get('never_worse_than')
        if floor:
            how += (f'; only choices never more than {100 * report["margin"]:g} points below '
                    f'`{floor}` on a training trace')
        lines += ['', f'Cross-validation of `{base}` (tuning {", ".join(report["tune"])}, {how}), '
                  'leave one trace out:', '']
        cv_rows = []
        for group in report['groups']:
            for condition in group['conditions']:
                cv_rows.append([condition, group['chosen_on_all'],
                                _pct(group['full_set_median'][condition]),
                                _pct(group['loto_median'][condition])])
        lines += _table(['condition', 'chosen on all traces', 'its median', 'LOTO median'],
                        cv_rows)
        for group in report['groups']:
            lines += ['', f'Held out ({", ".join(group["conditions"])}):', '']
            above = [f'{c}, above {floor}' for c in group['conditions']] if floor else []
            lines += _table(['trace left out', 'chosen on the others',
                             *group['conditions'], *above],
                            [[p['trace'], p['chosen'],
                              *[_pct(p['held_out_reduction'][c]) for c in group['conditions']],
                              *([_points(p['held_out_above_floor'][c])
                                 for c in group['conditions']] if floor else [])]
                             for p in group['per_trace']])
    return '\n'.join(lines) + '\n'


def plot_summary(summary: dict[str, Any], path: Path) -> None:
    """Per-trace reductions per setting and reference (one marker per trace), medians as
    bars, to a PNG."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    entries = {**summary['settings'], **summary['references']}
    names = list(entries)
    traces = list(summary['traces'])
    fig, ax = plt.subplots(figsize=(max(6.0, 0.7 * len(names) + 3.0), 5.0))
    markers = 'osD^v<>px*h'
    for k, trace in enumerate(traces):
        xs, ys = [], []
        for i, name in enumerate(names):
            for cell in entries[name]['per_trace']:
                if cell['trace'] == trace and cell['reduction'] is not None:
                    xs.append(i + 0.25 * ((k + 0.5) / max(len(traces), 1) - 0.5))
                    ys.append(100.0 * cell['reduction'])
        ax.scatter(xs, ys, s=18, marker=markers[k % len(markers)], label=trace, zorder=3)
    for i, name in enumerate(names):
        median = entries[name]['median_reduction']
        if median is not None:
            colour = 'tab:grey' if name in summary['references'] else 'tab:blue'
            ax.bar(i, 100.0 * median, width=0.6, color=colour, alpha=0.25, zorder=1)
        target = entries[name].get('target')
        if target is not None:
            ax.hlines(100.0 * target, i - 0.3, i + 0.3, colors='tab:red', linewidth=1.5, zorder=4)
    ax.set_xticks(range(len(names)), names, rotation=40, ha='right', fontsize=8)
    ax.set_ylabel('e_RMS reduction (%)')
    ax.set_title(f'{Path(summary["study"]).name}: per trace (markers), median (bars; grey: '
                 'references), target (red)', fontsize=9)
    ax.grid(True, axis='y', linewidth=0.3)
    if len(traces) <= 12:
        ax.legend(fontsize=7, loc='lower left')
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_outputs(run: StudyRun, summary: dict[str, Any], out: Path) -> list[Path]:
    """Write every output into ``out`` (created if missing); returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / name for name in OUTPUTS]
    write_rows_csv(run.rows, paths[0])
    write_json(run.rows, paths[1])
    write_json(summary, paths[2])
    paths[3].write_text(summary_markdown(summary), encoding='utf-8')
    plot_summary(summary, paths[4])
    return paths
