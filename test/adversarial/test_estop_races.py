"""The e-stop wins every race, across processes: random interleavings of the operator's and the
drive's services, sent at once from several clients.

Each try fires two to four calls (``/couch/{estop,reset,stop,enable}`` and
``/couch/drive/{estop,reset,stop}``, each from its own client, milliseconds apart) at the
plant node and the controller, waits for every answer and then for the drive's report, and
checks:

- after a try with an e-stop in it (the operator's or the drive's), the controller is in
  ``estop``, the drive reports ``estop``, and a setpoint sent straight to the drive does not
  move the couch (1 µm);
- after every try, the controller is in ``estop`` exactly when the drive is.

It also measures how long the two were apart on the e-stop during each try, as this
process sees their reports (the controller's motion status and the drive's ``drive_state``
arrive by the same middleware, so their transport delays largely cancel): the promise is
one control tick (10 ms). That is a timing figure, reported and not asserted (the long
form's report, ``bench/report_to_md``), with the timeline of every try above 10 ms.

``COUCH_RACE_TRIES`` sets the number of tries (default 8, the short form of ``make
test``); ``COUCH_RACE_REPORT`` names a JSON file for the summary (``bench/bench_estop_races.py``
runs the long form).
"""

from __future__ import annotations

import json
import os
import random
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger

from couch_interfaces import names, qos
from couch_interfaces.conversions import JointSample, Status, joint_state_to_msg

if TYPE_CHECKING:
    from conftest import Probe  # test/conftest.py

#: A reset this soon after an e-stop is refused (short, so that many tries fit in a test).
HOLD_S = 0.3
CALLS = ('estop', 'reset', 'stop', 'enable_on', 'enable_off',
         'drive_estop', 'drive_reset', 'drive_stop')
CLIENTS = 3


def drive_state(probe: Probe) -> str | None:
    status = probe.diagnostic('couch_plant')
    return None if status is None else status.values.get(names.DRIVE_STATE_KEY)


def agree(probe: Probe) -> bool:
    """The controller is in estop exactly when the drive is."""
    return (probe.motion_state() == 'estop') == (drive_state(probe) == 'estop')


def longest_disagreement_s(timeline: list[tuple[float, str, bool]], end_s: float) -> float:
    """The longest time, in ``timeline`` (when each change of the controller's and the
    drive's e-stop reached this process), that one was in estop and the other not, from a
    start where neither was; a disagreement still open counts until ``end_s``."""
    estop = {'controller': False, 'drive': False}
    since_s: float | None = None
    longest = 0.0
    for t, who, e in timeline:
        estop[who] = e
        if estop['controller'] != estop['drive']:
            since_s = t if since_s is None else since_s
        elif since_s is not None:
            longest, since_s = max(longest, t - since_s), None
    if since_s is not None:
        longest = max(longest, end_s - since_s)
    return longest


def test_the_estop_wins_random_races(room: Callable[..., Probe]) -> None:
    tries = int(os.environ.get('COUCH_RACE_TRIES', '8'))
    hold = f'estop_reset_hold_s:={HOLD_S}'
    probe = room('pps', hold, plant_params=(hold,))
    node = probe.node
    clients = []
    for _ in range(CLIENTS):
        c = {name: node.create_client(Trigger, getattr(names, f'SERVICE_{name.upper()}'))
             for name in ('estop', 'reset', 'stop', 'drive_estop', 'drive_reset', 'drive_stop')}
        c['enable'] = node.create_client(SetBool, names.SERVICE_ENABLE)
        clients.append(c)
    setpoint_pub = node.create_publisher(JointState, names.TOPIC_SETPOINT, qos.COMMAND)
    # When each state change reached this process (one executor: in arrival order).
    timeline: list[tuple[float, str, bool]] = []

    def arrived(t: float, topic: str, status: Status) -> None:
        name, values = status.name, status.values
        if topic == names.TOPIC_CORRECTION_STATUS and name == names.STATUS_MOTION:
            timeline.append((t, 'controller', values['to'] == 'estop'))
        elif topic == names.TOPIC_DIAGNOSTICS and name == 'couch_plant':
            timeline.append((t, 'drive', values.get(names.DRIVE_STATE_KEY) == 'estop'))
    probe.listeners.append(arrived)
    assert probe.spin(lambda: all(cl.service_is_ready() for c in clients for cl in c.values())
                      and drive_state(probe) is not None, 60)
    rng = random.Random(20261216)
    summary: dict = {'tries': tries, 'with_estop': 0, 'calls': 0, 'violations': [],
                     'agreement_s': [], 'disagreement_s': [], 'apart_over_10_ms': []}

    for k in range(tries):
        # Start from a running couch, motion enabled.
        probe.holding = True
        assert probe.spin(lambda: probe.motion_state() == 'idle'
                          and drive_state(probe) == 'running', 10), (k, drive_state(probe))
        n = rng.randint(2, 4)
        calls = [rng.choice(CALLS) for _ in range(n)]
        if rng.random() < 0.7 and not any('estop' in c for c in calls):
            calls[rng.randrange(n)] = rng.choice(('estop', 'drive_estop'))
        probe.holding = False  # the calls decide
        first_call_s, seen = time.monotonic(), len(timeline)
        futures = []
        for i, call in enumerate(calls):
            c = clients[i % CLIENTS]
            if call.startswith('enable'):
                futures.append(c['enable'].call_async(SetBool.Request(data=call == 'enable_on')))
            else:
                futures.append(c[call].call_async(Trigger.Request()))
            time.sleep(rng.uniform(0.0, 0.003))
        summary['calls'] += n
        assert probe.spin(lambda futures=futures: all(f.done() for f in futures), 10), calls
        # The drive's report, and the controller's answer to it: how long after the last
        # answer the two agree (as this process sees them), then 0.3 s more for any change.
        answered = time.monotonic()
        if probe.spin(lambda: agree(probe), 0.3):
            summary['agreement_s'].append(round(time.monotonic() - answered, 4))
        probe.spin(lambda: False, 0.3)
        controller, drive = probe.motion_state(), drive_state(probe)
        apart = longest_disagreement_s(timeline[seen:], time.monotonic())
        summary['disagreement_s'].append(round(apart, 4))
        if apart > 0.01:
            summary['apart_over_10_ms'].append({'try': k, 'calls': calls, 'apart_s': round(apart, 4),
                                    'timeline': [(round(t - first_call_s, 4), who, e)
                                                 for t, who, e in timeline[seen:]]})
        problems = []
        if not agree(probe):
            problems.append(f'controller {controller}, drive {drive}')
        if any('estop' in c for c in calls):
            summary['with_estop'] += 1
            if controller != 'estop' or drive != 'estop':
                problems.append(f'the e-stop was lost: controller {controller}, drive {drive}')
            here = probe.joints[-1].copy()
            goal = here + np.array([0.0, 0.0, 0.002, 0.0, 0.0, 0.0])
            start = len(probe.joints)
            setpoint_pub.publish(joint_state_to_msg(JointSample(probe.joint_names, goal,
                                                                stamp_ns=probe.now_ns())))
            probe.spin(lambda: False, 0.3)
            moved = float(np.abs(np.array(probe.joints[start:]) - here).max())
            if moved > 1e-6:
                problems.append(f'a direct setpoint moved the couch {moved * 1e3:.3f} mm')
        if problems:
            summary['violations'].append({'try': k, 'calls': calls, 'problems': problems})
        # Back to a running couch: after the hold, reset (the controller resets the drive).
        # The drive may refuse a reset within the hold of an e-stop the controller sent again
        # (the controller then follows it back into estop): wait out the hold once more.
        for _ in range(5):
            if probe.motion_state() not in ('estop', 'stopped', 'fault') and \
                    drive_state(probe) == 'running':
                break
            probe.spin(lambda: False, HOLD_S + 0.05)
            probe.call('reset')
            probe.spin(lambda: False, 0.2)
        probe.press(False)

    lags = sorted(summary.pop('agreement_s'))
    if lags:
        summary['agreement_after_last_answer_s'] = {
            'tries': len(lags), 'median': lags[len(lags) // 2],
            'p99': lags[min(len(lags) - 1, int(0.99 * len(lags)))], 'max': lags[-1]}
    apart = sorted(summary.pop('disagreement_s'))
    summary['longest_disagreement_per_try_s'] = {
        'median': apart[len(apart) // 2], 'p99': apart[min(len(apart) - 1, int(0.99 * len(apart)))],
        'max': apart[-1], 'over_10_ms': sum(a > 0.01 for a in apart)}
    report = os.environ.get('COUCH_RACE_REPORT')
    if report:
        with open(report, 'w', encoding='utf-8') as f:
            json.dump(summary, f, indent=2)
    for name, process in probe.processes.items():
        assert process.returncode is None, f'{name} died:\n{process.output()}'
    assert summary['violations'] == [], json.dumps(summary['violations'][:5], indent=1)
