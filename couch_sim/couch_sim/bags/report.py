"""``couch_bag_report``: a summary and plots of a bag of the suite.

    couch_bag_report BAG --out DIR

writes ``DIR/summary.json`` — topics (type, count, rate), duration, and when the topics are
there, tracking e_RMS (static from ``/patient/tumor_position``, tracked from
``/couch/tracking_error``, and the reduction) and setup residuals (from the ``settled``
statuses on ``/couch/correction_status``) — and PNG plots: ``tumour.png`` (tumour position),
``couch_pose.png`` (table-top translation and rotation), ``tracking_error.png`` and
``joints.png`` (joint positions against setpoints). Exit status 0, or 2 for a bag it cannot
read (with the reason).
"""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader
from scipy.spatial.transform import Rotation

from couch_interfaces import names
from couch_sim.bags.storage import jazzy_typestore
from couch_sim.bags.traces import rms_3d_mm
from couch_sim.errors import BagError

#: What --help says it does, and its example command line.
_SUMMARY = (
    'Summarizes a bag of the suite: writes DIR/summary.json (topics with type, count and '
    'rate, duration, tracking e_RMS and setup residuals when their topics are there) and '
    'PNG plots of the tumour position, the table-top pose, the tracking error and the '
    'joints against their setpoints. Exit status 0, or 2 for a bag it cannot read (with the'
    ' reason).'
)
_EXAMPLE = 'couch_bag_report couch_demo_output/20261213_231950/bag --out report'

WANTED = {names.TOPIC_TUMOR_POSITION, names.TOPIC_TRACKING_ERROR, names.TOPIC_TABLE_TOP_POSE,
          names.TOPIC_JOINT_STATES, names.TOPIC_SETPOINT, names.TOPIC_CORRECTION_STATUS,
          names.TOPIC_REFERENCE_POSE}


def _stamp(msg: Any) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def read_bag(path: Path) -> tuple[dict[str, dict], dict[str, list], float, float]:
    """(topic table, decoded messages of the WANTED topics as (t_s, msg), start, end)."""
    try:
        reader = AnyReader([path], default_typestore=jazzy_typestore())
        reader.open()
    except Exception as err:  # noqa: BLE001
        raise BagError(f'{path}: cannot open: {err}') from None
    try:
        table: dict[str, dict] = {}
        for c in reader.connections:
            entry = table.setdefault(c.topic, {'type': c.msgtype, 'count': 0})
            entry['count'] += c.msgcount
        data: dict[str, list] = defaultdict(list)
        conns = [c for c in reader.connections if c.topic in WANTED]
        for conn, t_ns, raw in reader.messages(connections=conns):
            data[conn.topic].append((t_ns * 1e-9, reader.deserialize(raw, conn.msgtype)))
        start, end = reader.start_time * 1e-9, reader.end_time * 1e-9
    finally:
        reader.close()
    duration = max(end - start, 0.0)
    for entry in table.values():
        entry['rate_hz'] = entry['count'] / duration if duration > 0 else 0.0
    return table, data, start, end


def _xyz(msgs: list, attr: str) -> tuple[np.ndarray, np.ndarray]:
    t = np.array([_stamp(m) for _, m in msgs])
    v = np.array([[getattr(m, attr).x, getattr(m, attr).y, getattr(m, attr).z] for _, m in msgs])
    return t, v.reshape(-1, 3)


def summarize(path: Path) -> tuple[dict, dict[str, list], float]:
    table, data, start, end = read_bag(path)
    summary: dict[str, Any] = {'bag': str(path), 'duration_s': end - start, 'start_s': start,
                               'topics': table}
    if data.get(names.TOPIC_TUMOR_POSITION) and data.get(names.TOPIC_TRACKING_ERROR):
        _, tumour = _xyz(data[names.TOPIC_TUMOR_POSITION], 'point')
        _, error = _xyz(data[names.TOPIC_TRACKING_ERROR], 'vector')
        static, tracked = rms_3d_mm(tumour), rms_3d_mm(error)
        summary['tracking'] = {'e_rms_static_mm': static, 'e_rms_tracking_mm': tracked,
                               'reduction': 1.0 - tracked / static if static > 0 else 0.0,
                               'samples': len(error)}
    residuals = []
    for _, msg in data.get(names.TOPIC_CORRECTION_STATUS, []):
        values = {kv.key: kv.value for kv in msg.values}
        if values.get('result') == 'settled':
            residuals.append({k: float(values[k]) for k in
                              ('residual_mm', 'residual_deg', 'move_time_s', 'predicted_move_time_s')
                              if k in values} | {k: float(values[k]) for k in
                                                  ('table_top_residual_mm', 'table_top_residual_deg')
                                                  if k in values})
    if residuals:
        summary['setup'] = {'corrections': residuals, 'final_residual_mm': residuals[-1]['residual_mm'],
                            'final_residual_deg': residuals[-1]['residual_deg']}
    return summary, data, start


def plot_all(data: dict[str, list], start: float, out: Path) -> list[str]:
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    written = []
    axes_names = ('x lateral', 'y longitudinal', 'z vertical')

    def save(fig: Any, name: str) -> None:
        fig.tight_layout()
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        written.append(name)

    for topic, attr, name, title in (
            (names.TOPIC_TUMOR_POSITION, 'point', 'tumour.png', 'tumour displacement'),
            (names.TOPIC_TRACKING_ERROR, 'vector', 'tracking_error.png', 'tracking error')):
        if data.get(topic):
            t, v = _xyz(data[topic], attr)
            fig, ax = plt.subplots(figsize=(9, 4))
            for k in range(3):
                ax.plot(t - start, v[:, k] * 1e3, lw=0.8, label=axes_names[k])
            ax.set_xlabel('time (s)')
            ax.set_ylabel('mm')
            ax.set_title(f'{title} ({topic})')
            ax.legend(fontsize=8)
            ax.grid(True, lw=0.3)
            save(fig, name)
    if data.get(names.TOPIC_TABLE_TOP_POSE):
        msgs = data[names.TOPIC_TABLE_TOP_POSE]
        t = np.array([_stamp(m) for _, m in msgs]) - start
        p = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for _, m in msgs])
        q = np.array([[m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z,
                       m.pose.orientation.w] for _, m in msgs])
        angles = np.degrees(Rotation.from_quat(q).as_rotvec())
        fig, (a1, a2) = plt.subplots(2, 1, sharex=True, figsize=(9, 6))
        for k in range(3):
            a1.plot(t, p[:, k] * 1e3, lw=0.8, label=axes_names[k])
            a2.plot(t, angles[:, k], lw=0.8, label=f'about {axes_names[k].split()[0]}')
        a1.set_ylabel('translation (mm)')
        a2.set_ylabel('rotation vector (deg)')
        a2.set_xlabel('time (s)')
        a1.set_title(f'couch pose ({names.TOPIC_TABLE_TOP_POSE})')
        for a in (a1, a2):
            a.legend(fontsize=8)
            a.grid(True, lw=0.3)
        save(fig, 'couch_pose.png')
    if data.get(names.TOPIC_JOINT_STATES):
        msgs = data[names.TOPIC_JOINT_STATES]
        joint_names = list(msgs[0][1].name)
        t = np.array([_stamp(m) for _, m in msgs]) - start
        q = np.array([list(m.position) for _, m in msgs])
        fig, ax = plt.subplots(figsize=(9, 5))
        for k, n in enumerate(joint_names):
            line, = ax.plot(t, q[:, k] * 1e3, lw=0.8, label=n)
            sp = [(s, m) for s, m in data.get(names.TOPIC_SETPOINT, []) if n in m.name]
            if sp:
                ts = np.array([_stamp(m) for _, m in sp]) - start
                qs = np.array([m.position[list(m.name).index(n)] for _, m in sp])
                ax.step(ts, qs * 1e3, where='post', color=line.get_color(), lw=0.8, ls='--')
        ax.set_xlabel('time (s)')
        ax.set_ylabel('position (mm or mrad)')
        ax.set_title('joint positions (solid) and setpoints (dashed)')
        ax.legend(fontsize=7, ncol=3)
        ax.grid(True, lw=0.3)
        save(fig, 'joints.png')
    return written


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog='couch_bag_report', description=textwrap.fill(_SUMMARY, 88),
        epilog=f'example:\n  {_EXAMPLE}', formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('bag', type=Path)
    parser.add_argument('--out', type=Path, required=True)
    args = parser.parse_args(argv)
    try:
        summary, data, start = summarize(args.bag)
    except BagError as err:
        print(f'couch_bag_report: {err}', file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    summary['plots'] = plot_all(data, start, args.out)
    (args.out / 'summary.json').write_text(json.dumps(summary, indent=2, default=float))
    line = {k: summary[k] for k in ('duration_s',)}
    if 'tracking' in summary:
        line.update(summary['tracking'])
    if 'setup' in summary:
        line.update({k: summary['setup'][k] for k in ('final_residual_mm', 'final_residual_deg')})
    print(json.dumps(line))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
