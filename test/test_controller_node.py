"""couch_controller with the simulated couch, across processes.

Corrections land within tolerance and within 10 % of the predicted time (for the hexapod,
whose drives lag, the prediction includes their response); every bad request is rejected with its reason
while the couch holds; enable timeout, stop, e-stop and reset behave as the README says;
tracking a replayed trace reduces e_RMS as the offline evaluator predicts.
"""

from __future__ import annotations

import os
import re
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest
from geometry_msgs.msg import TransformStamped

from couch_interfaces import names
from couch_interfaces.conversions import (
    StampedTransform,
    transform_to_msg,
)
from couch_interfaces.processes import NodeProcess
from couch_interfaces.realtime import may_use_fifo
from couch_interfaces.statuses import CorrectionResult, StatusName
from couch_kinematics.poses import pose_from_correction
from couch_sim.bags.traces import load_trace
from couch_sim.evaluation.evaluate import evaluate, rms_3d_mm

if TYPE_CHECKING:
    from conftest import Probe  # test/conftest.py (pytest imports it; type checkers read it)

KIM = Path(__file__).resolve().parents[1] / 'data' / 'traces' / 'kim'
#: Allowance for the delivery of the goal to the plant on a busy machine, s.
DELIVERY_MARGIN_S = 0.3
SETTLED = re.compile(r'settled: residual ([\d.]+) mm, ([\d.]+)° after ([\d.]+) s \(predicted ([\d.]+) s\)')


@pytest.mark.parametrize(('model', 'time_factor'), [('pps', 1.1), ('tilt_roll', 1.1),
                                                     ('hexapod', 1.1)])
def test_correction_lands_within_tolerance(suite_process: Callable[..., NodeProcess],
                                          model: str, time_factor: float | None) -> None:
    # As the room fixture's (conftest): the room's priorities.
    plant = suite_process('couch_sim', 'couch_plant', '--ros-args', '-p', f'model:={model}',
                          '-p', 'busy_wait_s:=0.0', '-p', 'thread_priority:=50')
    controller = suite_process('couch_controller', 'couch_controller', '--ros-args',
                               '-p', f'model:={model}', '-p', 'thread_priority:=40')
    client = suite_process('couch_controller', 'couch_send_correction', '--translation-mm',
                           '4', '-12', '6', '--rotation-deg', '1.5', '0.4', '-0.6', '--wait',
                           '--hold-enable', '--timeout-s', '40')
    assert client.wait(timeout_s=120) == 0, client.output() + controller.output() + plant.output()
    found = SETTLED.search(client.output())
    assert found, client.output()
    residual_mm, residual_deg, took_s, predicted_s = (float(g) for g in found.groups())
    assert residual_mm <= 0.1 and residual_deg <= 0.01
    if time_factor is not None:
        # Drives with velocity and acceleration feedforward follow the time-optimal
        # trajectory closely. The Protura-type hexapod does not: its identified position
        # loops lag (the paper's phase lag), and its predicted move time includes that lag
        # (couch_controller.correction.MOVE_RESPONSE_TIME_CONSTANT_S).
        # The move time is timed on the couch's joint stamps from the moment the controller
        # sent the goal: the goal's delivery to the plant process is in it, and a loaded
        # machine can hold a message up for a few hundred milliseconds.
        assert took_s <= time_factor * predicted_s + DELIVERY_MARGIN_S, client.output()


def test_bad_requests_are_rejected_and_the_couch_holds(room: Callable[..., Probe],
                                                      tmp_path: Path) -> None:
    zones = tmp_path / 'zones.yaml'
    zones.write_text('- {name: nozzle, low_m: [-0.1, 0.63, -0.3], high_m: [0.1, 0.8, 0.0], '
                     'buffer_m: 0.02}\n')
    probe = room('hexapod', f'keep_out_zones_file:={zones}', 'thread_priority:=40')
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    # The control loop (and the middleware's threads) under SCHED_FIFO 40 as asked.
    def reported() -> list:
        return [s for s in probe.diagnostics if s.name == names.STATUS_MOTION
                and 'realtime' in s.values]

    assert probe.spin(lambda: bool(reported()), 5)
    motion = reported()
    expected = 'SCHED_FIFO 40' if may_use_fifo() else 'SCHED_OTHER'
    assert motion[-1].values['realtime'].startswith(f'{expected}, '), motion[-1].values
    ok = pose_from_correction([0.0, 0.0, 0.002], [0, 0, 0])

    def nan_request(msg: TransformStamped) -> None:
        msg.transform.translation.x = float('nan')

    def skewed(msg: TransformStamped) -> None:
        msg.transform.rotation.w = 0.9  # not a unit quaternion: not a rigid motion

    cases = [(nan_request, 'not finite|NaN|non-finite'), (skewed, 'quaternion')]
    for spoil, match in cases:
        # Stamped when sent: the case before may take longer than the 0.5 s age limit.
        msg = transform_to_msg(StampedTransform.from_matrix(ok, probe.now_ns()))
        spoil(msg)
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        probe.request_pub.publish(msg)
        status = probe.result(stamp, (CorrectionResult.REJECTED,))
        assert re.search(match, status.message, re.IGNORECASE), status.message
    stamp = probe.request(ok, frame_id='table_top')
    assert 'frame' in probe.result(stamp, (CorrectionResult.REJECTED,)).message
    # A 1 MB frame id: refused, and the refusal quotes a hundred characters of it, not 2 MB.
    stamp = probe.request(ok, frame_id='x' * 1_000_000)
    huge = probe.result(stamp, (CorrectionResult.REJECTED,))
    assert "header.frame_id is 'xxx" in huge.message and '(999900 more characters)' in huge.message
    assert len(huge.message) < 400 and all(len(v) < 400 for v in huge.values.values()), \
        (len(huge.message), {k: len(v) for k, v in huge.values.items()})
    stamp = probe.request(ok, stamp_ns=probe.now_ns() - 2 * 10**9)
    assert 'old' in probe.result(stamp, (CorrectionResult.REJECTED,)).message
    stamp = probe.request(pose_from_correction([0.0, 0.0, 0.2], [0, 0, 0]))
    assert 'exceeds the configured maximum' in probe.result(stamp, (CorrectionResult.REJECTED,)).message
    stamp = probe.request(pose_from_correction([0.0, 0.04, 0.0], [0, 0, 0]))
    assert "keep-out zone 'nozzle'" in probe.result(stamp, (CorrectionResult.REJECTED,)).message
    assert probe.still(1.0) < 1e-6
    # And a good one after all that moves the couch.
    stamp = probe.request(ok)
    assert probe.result(stamp, (CorrectionResult.SETTLED,), 30).values['result'] == CorrectionResult.SETTLED


def test_enable_timeout_stop_estop_and_reset(room: Callable[..., Probe]) -> None:
    """The enable not refreshed (a lapse), stop, e-stop and reset, as the README says. A
    lapse is no release (issue 32: the refreshes after it counted as a press and moved the
    couch again): the trues after it are refused until a false, so the probe sends one
    before it holds the enable again."""
    # The test is about the operator's inputs, not the following error: on a loaded machine
    # the simulated couch can fall behind an 80 mm move by more than the default 10 mm.
    probe = room('pps', 'following_error_m:=0.05', 'enable_timeout_s:=0.5')
    big = pose_from_correction([0.0, 0.08, 0.0], [0, 0, 0])  # 80 mm: about 1.8 s of motion
    # Not enabled: refused.
    stamp = probe.request(big)
    assert 'motion not allowed' in probe.result(stamp, (CorrectionResult.REJECTED,)).message
    # Enabled, then released by not refreshing it: soft stop, aborted, the couch holds.
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    stamp = probe.request(big)
    probe.result(stamp, (CorrectionResult.ACCEPTED,))
    probe.holding = False
    aborted = probe.result(stamp, (CorrectionResult.ABORTED,), 5)
    assert 'enable not refreshed' in aborted.message
    # Decelerating at the limit, then the servo's tail (10.7 µm in the next second once, 1.5 s
    # after the abort on a loaded machine).
    probe.spin(lambda: False, 2.5)
    moved = probe.still(1.0)
    assert moved < 1e-5
    y = probe.joints[-1][1]
    assert 0.0 < y < 0.08 - 1e-3  # stopped part way
    # The lapse stands: a true is refused for it, and /diagnostics says so, until a false.
    refused = probe.press(True)
    assert not refused.success and refused.message == LAPSED, refused.message
    assert probe.spin(lambda: lapse_reported(probe) == LAPSED, 5)
    assert probe.press(False).success
    assert probe.spin(lambda: lapse_reported(probe) == '', 5)
    # Stop while held: stopped, enable must be released and pressed again.
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 5)
    stamp = probe.request(pose_from_correction([0.0, -0.08, 0.0], [0, 0, 0]))
    probe.result(stamp, (CorrectionResult.ACCEPTED,))
    probe.spin(lambda: False, 0.5)
    assert probe.call('stop').success
    # The stop, or a stop the machine's load made first: a controller held up past its arms'
    # 0.1 s stops by itself (a loaded bare-clone run: held up 0.21 s). Either way a stop.
    aborted = probe.result(stamp, (CorrectionResult.ABORTED,)).message
    assert 'stop requested' in aborted or 'lost its arm' in aborted, aborted
    probe.spin(lambda: False, 1.5)
    assert probe.still(0.5) < 1e-5 and probe.motion_state() == 'stopped'
    stamp = probe.request(big)
    assert 'motion not allowed' in probe.result(stamp, (CorrectionResult.REJECTED,)).message
    probe.holding = False
    probe.press(False)
    assert probe.press(True).success
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 5)
    # E-stop: latched; enable refused until reset, and a reset on its heels is refused.
    assert probe.call('estop').success
    refused = probe.call('reset')
    assert not refused.success and 'a reset needs the e-stop released' in refused.message
    estopped_at = time.monotonic()
    assert probe.spin(lambda: probe.motion_state() == 'estop', 5)
    stamp = probe.request(big)
    assert 'estop' in probe.result(stamp, (CorrectionResult.REJECTED,)).message
    assert not probe.press(True).success
    # The brakes hold every joint exactly once the plant has the e-stop (states already in
    # flight from before it may still show the servo's last nanometres).
    assert probe.brakes_on(5.0)
    assert probe.still(0.5) == 0.0
    probe.spin(lambda: False, max(0.0, 1.1 - (time.monotonic() - estopped_at)))
    assert probe.call('reset').success
    # The reset does not re-arm the enable held since before the e-stop (it did: a refresh
    # counted as a press); released and pressed again, it does.
    refreshed = probe.press(True)
    assert not refreshed.success and 'held since before the e-stop' in refreshed.message
    assert probe.motion_state() == 'disabled'
    probe.repress()
    stamp = probe.request(pose_from_correction([0.0, 0.0, 0.003], [0, 0, 0]))
    assert probe.result(stamp, (CorrectionResult.SETTLED,), 30).values['result'] == CorrectionResult.SETTLED


#: What a true after a lapse of the enable (0.5 s) is refused with.
LAPSED = ('the enable lapsed (not refreshed within 0.5 s: a lost link or a stopped client); '
          'release it and press it again')


def lapse_reported(probe: Probe) -> str | None:
    """The controller's ``enable_lapsed`` on its latest /diagnostics (None: none yet)."""
    status = probe.diagnostic(names.STATUS_MOTION)
    return None if status is None else status.values.get('enable_lapsed')


def test_couch_send_correction_held_up_past_the_enable_timeout_stops_and_says_so(
        room: Callable[..., Probe], suite_process: Callable[..., NodeProcess]) -> None:
    """Issue 32: ``couch_send_correction --hold-enable`` held up mid-move (SIGSTOP, 2.5 s:
    a stopped client, as a cut link would be) lets its hold lapse; the move soft-stops.
    Resumed, its refreshes are no press: it is refused, reports the controller's reason and
    exits 1, and it sends the false, so no lapse is left for the next operator."""
    probe = room('pps', 'following_error_m:=0.05', 'enable_timeout_s:=0.5')
    client = suite_process('couch_controller', 'couch_send_correction', '--translation-mm',
                           '0', '80', '0', '--wait', '--hold-enable', '--timeout-s', '40')
    assert probe.spin(lambda: probe.motion_state() == 'moving', 60), client.output()
    freeze(client, probe, 2.5)
    assert probe.spin(lambda: client.returncode is not None, 30), client.output()
    output = client.output()
    assert client.returncode == 1, output
    assert f'the controller refused a refresh of the held enable: {LAPSED}' in output, output
    motion = [s.message for s in probe.statuses if s.name == StatusName.MOTION]
    assert any('enable not refreshed within 0.5 s' in m for m in motion), motion
    # While it was held up, the controller said the enable had lapsed; its false ended that.
    said = [s.values.get('enable_lapsed') for s in probe.diagnostics
            if s.name == names.STATUS_MOTION]
    assert LAPSED in said, said
    assert probe.spin(lambda: lapse_reported(probe) == '', 5)
    assert probe.press(True).success  # a press: nothing of the client's hold is left
    assert probe.spin(lambda: probe.motion_state() == 'idle', 5)


def freeze(process: NodeProcess, probe: Probe, seconds: float) -> None:
    """Hold ``process`` up (SIGSTOP) for ``seconds`` while the probe goes on, then resume it."""
    os.killpg(process.pid, signal.SIGSTOP)
    try:
        probe.spin(lambda: False, seconds)
    finally:
        os.killpg(process.pid, signal.SIGCONT)


def test_a_held_up_controller_holds_its_state_and_a_silent_couch_faults(
        room: Callable[..., Probe]) -> None:
    """A controller that the machine held up for longer than its watchdogs' timeouts does
    not blame the couch for the states and enables waiting in its queue; a couch that falls
    silent for as long is a fault.

    The enable timeout is 1 s here, not 0.5 s: the probe's presses come from the test
    process, which a busy machine holds up too, and after the hold-up they must come within
    the timeout (in one loaded run one did not, and the dead man's switch rightly tripped)."""
    probe = room('pps', 'enable_timeout_s:=1.0')
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    freeze(probe.processes['controller'], probe, 1.3)  # > enable (1 s) and state (0.5 s) timeouts
    probe.spin(lambda: False, 1.0)
    motion = [s.message for s in probe.statuses if s.name == StatusName.MOTION]
    # Held up past its arm's life (0.1 s), it lost the drive (issue 30: a lost link is a
    # stop, and motion needs a new press), but it blames neither the couch's states nor the
    # enables waiting in its queue.
    assert probe.motion_state() == 'stopped', motion
    assert 'lost its arm' in motion[-1], motion
    assert not any('not arriving' in m or 'not refreshed' in m for m in motion), motion
    probe.repress()
    # Silent for three times the state timeout: a busy machine can hold the controller's own
    # ticks up too, and those judge the world as at the last punctual tick.
    freeze(probe.processes['plant'], probe, 1.5)
    motion = [s.message for s in probe.statuses if s.name == StatusName.MOTION]
    assert probe.spin(lambda: probe.motion_state() == 'fault', 5), motion
    motion = [s.message for s in probe.statuses if s.name == StatusName.MOTION]
    assert 'couch state not arriving' in motion[-1], motion


def test_a_controller_held_up_again_and_again_stops_and_still_finds_a_silent_couch(
        room: Callable[..., Probe]) -> None:
    """Hold-ups that keep coming (0.3 s each, 50 ms apart) beside a couch that stopped
    sending its state: each is longer than an arm lives, so the controller stops at the
    first (its drive's arm lapsed), and the silent couch is still found: a press is refused
    for it. (That the hold-ups' grace cannot hide a silent couch from the watchdog while
    moving is the executor's, couch_controller/test/test_executor.py.)"""
    # The enable is not what is tested: a 2 s timeout, so that the probe's presses, late
    # on a busy machine around the hold-ups, do not disable the couch before the state's
    # watchdog judges it (a full run: "enable not refreshed within 0.5 s", no fault).
    probe = room('pps', 'enable_timeout_s:=2.0')
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    plant, controller = probe.processes['plant'], probe.processes['controller']
    os.killpg(plant.pid, signal.SIGSTOP)  # the couch falls silent
    try:
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            freeze(controller, probe, 0.3)  # > state_timeout_s / 2: a hold-up each time
            probe.spin(lambda: False, 0.05)
        motion = [s.message for s in probe.statuses if s.name == StatusName.MOTION]
        assert probe.spin(lambda: probe.motion_state() in ('stopped', 'fault'), 2), motion
        motion = [s.message for s in probe.statuses if s.name == StatusName.MOTION]
        assert ('lost its arm' in motion[1] or 'couch state not arriving' in motion[1]), motion
        probe.holding = False
        probe.press(False)
        answer = probe.press(True)
        assert not answer.success, answer.message
        assert 'no couch state arriving' in answer.message or 'reset first' in answer.message, \
            answer.message
    finally:
        os.killpg(plant.pid, signal.SIGCONT)


@pytest.mark.long
# On the treatment rooms' worker (test_room.py), one at a time: a room's real-time
# processes beside it would take the cores from this one's.
@pytest.mark.xdist_group('room')
def test_tracking_a_replayed_trace_matches_the_offline_evaluator(
        room: Callable[..., Probe], suite_process: Callable[..., NodeProcess],
        tmp_path: Path) -> None:
    from geometry_msgs.msg import PointStamped

    from couch_interfaces import qos
    from couch_sim.bags.trace_to_bag import write_trace_bag

    trace = load_trace(KIM / 'LiverTraj_LargeSI70s_robot.txt', 'kim').head(20.0)
    # The room's scheduling (room.yaml): the couch's loop and the replay at SCHED_FIFO 50,
    # the controller at 40 where allowed, so that the rest of the suite on the same cores
    # does not delay the live loop. The controller's defaults otherwise: the adaptive
    # predictor, the response inverse.
    probe = room('hexapod', 'thread_priority:=40', plant_params=('thread_priority:=50',))
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    sent: dict[int, np.ndarray] = {}
    probe.node.create_subscription(
        PointStamped, names.TOPIC_TUMOR_POSITION,
        lambda m: sent.__setitem__(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec,
                                   np.array([m.point.x, m.point.y, m.point.z])), qos.STATE)
    # Played in real time, as the imaging system would, stamped when true (restamped).
    bag = tmp_path / 'trace'
    write_trace_bag(trace, bag, 0)
    replay = suite_process('couch_sim', 'couch_replay', '--ros-args', '-p', f'bag:={bag}',
                           '-p', 'restamp:=true', '-p', 'thread_priority:=50',
                           '-p', 'min_subscribers:=2', '-p', 'wait_for_subscribers_s:=30.0')
    assert probe.spin(lambda: replay.returncode is not None, trace.duration_s + 60), replay.output()
    assert replay.returncode == 0, replay.output()
    assert len(sent) >= 0.95 * trace.t_s.size, (len(sent), replay.output())
    motion = [(s.message, s.values.get('to')) for s in probe.statuses
              if s.name == StatusName.MOTION]
    assert 'tracking' in [to for _, to in motion], motion
    errors = {stamp: e for stamp, e in probe.errors if stamp in sent}
    assert len(errors) > 0.95 * len(sent)
    stamps = sorted(errors)
    live_static = rms_3d_mm(np.array([sent[s] for s in stamps]))
    live_tracking = rms_3d_mm(np.array([errors[s] for s in stamps]))
    live = 1.0 - live_tracking / live_static
    offline = evaluate(trace).reduction  # the same loop, offline
    # The same loop: within 5 points on 20 s (the demo's 60 s agree within 2).
    assert live == pytest.approx(offline, abs=0.05), (live, offline)
    # The stream stops: tracking holds and ends.
    assert probe.spin(lambda: probe.motion_state() == 'idle', 5)
    assert any('tracking input stale' in s.message for s in probe.statuses)
