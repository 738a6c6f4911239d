"""The probes of the safety review, replayed across processes: bad input never moves the couch.

Each test replays one finding against the plant node and the controller (the PPS, whose
servo rests exactly where it is held) and asserts that the couch did not move by more than
1 µm where it must not, that the refusal was reported, and that every node lived.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from std_srvs.srv import SetBool

from couch_interfaces import names, qos
from couch_interfaces.conversions import StampedTransform, pose_to_msg
from couch_interfaces.statuses import CorrectionResult, StatusName
from couch_kinematics.poses import pose_from_correction

if TYPE_CHECKING:
    from conftest import Probe  # test/conftest.py

#: Largest motion allowed where the couch must hold, m or rad.
HOLD = 1e-6


def alive(probe: Probe) -> None:
    for name, process in probe.processes.items():
        assert process.returncode is None, f'{name} died:\n{process.output()}'


def tracking(probe: Probe, seconds: float, position_m: object = (0.0, 0.0, 0.0),
             rate_hz: float = 10.0) -> None:
    """Publish ``position_m`` at ``rate_hz`` for ``seconds``, spinning in between."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        probe.tumour(position_m)
        probe.spin(lambda: False, 1.0 / rate_hz)


def tracking_starts(probe: Probe, timeout_s: float = 5.0,
                    position_m: object = (0.0, 0.0, 0.0)) -> bool:
    """Publish ``position_m`` at 10 Hz until the controller tracks (True) or ``timeout_s``
    passes: the positions come from this process, which a loaded machine holds up."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if probe.motion_state() == 'tracking':
            return True
        tracking(probe, 0.1, position_m)
    return probe.motion_state() == 'tracking'


def transitions(probe: Probe) -> list[str]:
    return [s.message for s in probe.statuses if s.name == StatusName.MOTION]


def refused(probe: Probe, kind: str) -> int:
    status = probe.diagnostic(StatusName.TUMOUR_INPUT)
    return 0 if status is None else int(status.values.get(f'refused.{kind}', '0'))


def test_a_future_stamped_tumour_position_neither_tracks_nor_blocks(
        room: Callable[..., Probe]) -> None:
    probe = room('pps')
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    start = len(probe.joints)
    probe.tumour((0.0, 0.005, 0.0), probe.now_ns() + 60 * 10**9)
    probe.spin(lambda: refused(probe, 'future') == 1, 3)
    assert refused(probe, 'future') == 1
    assert probe.motion_state() == 'idle', transitions(probe)
    # The samples after it are taken: tracking starts (about a zero displacement: no motion).
    tracking(probe, 1.5)
    assert 'idle → tracking: tracking started' in transitions(probe)
    moved = probe.moved_since(start)
    assert moved < HOLD
    alive(probe)


def test_tracking_after_an_aborted_correction_stays_where_the_couch_stopped(
        room: Callable[..., Probe]) -> None:
    # About the tracking baseline, not the following error: on a loaded machine the simulated
    # couch can fall behind the 80 mm move by more than the default 10 mm. Nor the enable: a
    # 2 s timeout, since the presses come from this process, which a loaded suite's run held
    # up past the default 0.5 s in the first correction (it aborted, and never settled).
    probe = room('pps', 'following_error_m:=0.05', 'enable_timeout_s:=2.0',
                 'tracking_timeout_s:=2.0')
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    first = probe.request(pose_from_correction([0.0, 0.0, 0.003], [0, 0, 0]))
    probe.result(first, (CorrectionResult.SETTLED,), 30)
    probe.repress()
    second = probe.request(pose_from_correction([0.0, 0.08, 0.0], [0, 0, 0]))
    probe.result(second, (CorrectionResult.ACCEPTED,))
    probe.spin(lambda: False, 0.6)
    assert probe.call('stop').success
    probe.result(second, (CorrectionResult.ABORTED,))
    assert probe.brakes_on(5.0) or probe.still(0.5) < HOLD
    probe.spin(lambda: False, 1.0)
    probe.repress()
    start = len(probe.joints)
    tracking(probe, 2.0)
    assert 'idle → tracking: tracking started' in transitions(probe)
    moved = probe.moved_since(start)
    assert moved < HOLD, f'the couch moved {moved * 1e3:.3f} mm towards the old target'
    alive(probe)


def test_implausible_tumour_positions_are_refused_and_then_tracking_stops(
        room: Callable[..., Probe]) -> None:
    # A 2 s enable timeout: the presses come from this process, which also streams the
    # tumour, and a loaded suite's run held it up past the default 0.5 s mid-tracking.
    probe = room('pps', 'enable_timeout_s:=2.0',
                 'tracking_timeout_s:=2.0')
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    assert tracking_starts(probe), transitions(probe)
    tracking(probe, 0.5)
    start = len(probe.joints)
    probe.tumour((0.0, 0.05, 0.0))  # one 50 mm sample
    tracking(probe, 1.0)
    assert probe.motion_state() == 'tracking', transitions(probe)
    # 1 m, held for 2 s; at 50 Hz, so that three refusals come well within the 0.5 s after
    # which the stale watchdog would end tracking first on a loaded machine.
    tracking(probe, 2.0, (1.0, 0.0, 0.0), rate_hz=50.0)
    assert probe.motion_state() == 'stopped', transitions(probe)
    assert 'refused in a row' in transitions(probe)[-1]
    tracking(probe, 0.2, (0.0, 0.05, 0.0), rate_hz=1000.0)  # a burst of them
    probe.spin(lambda: refused(probe, 'displacement') >= 4, 3)
    moved = probe.moved_since(start)
    assert moved < HOLD
    assert refused(probe, 'displacement') >= 4
    alive(probe)


def test_a_repeated_request_executes_once_and_a_flood_moves_one_correction(
        room: Callable[..., Probe]) -> None:
    # A 2 s enable timeout: the test's presses come from a process that floods requests at
    # 200 Hz, and on a busy machine a press once came 0.5 s late; the lapse then released
    # the enable, and the next refresh, a new press, took a second correction (a lapse is
    # no release now: the refreshes after it are refused until a false, issue 32).
    probe = room('pps', 'enable_timeout_s:=2.0')
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    z0 = probe.joints[-1][2]
    one_mm = pose_from_correction([0.0, 0.0, 0.001], [0, 0, 0])
    stamp = probe.now_ns()
    end = time.monotonic() + 2.0
    while time.monotonic() < end:  # the same request at 200 Hz
        probe.request(one_mm, stamp_ns=stamp)
        probe.spin(lambda: False, 0.005)
    probe.result(stamp, (CorrectionResult.SETTLED,), 30)
    duplicates = [s for s in probe.statuses if s.values.get('request_stamp_ns') == str(stamp)
                  and 'duplicate' in s.message]
    assert duplicates
    accepted = [s for s in probe.statuses if s.values.get('result') == CorrectionResult.ACCEPTED]
    assert len(accepted) == 1
    # Distinct requests at 200 Hz while the enable stays held: none of them executes.
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        probe.request(one_mm)
        probe.spin(lambda: False, 0.005)
    probe.spin(lambda: False, 1.0)
    accepted = [s for s in probe.statuses if s.values.get('result') == CorrectionResult.ACCEPTED]
    assert len(accepted) == 1
    assert any('one correction per press' in s.message for s in probe.statuses)
    assert abs(probe.joints[-1][2] - z0 - 0.001) < 2e-4
    alive(probe)


def test_tracking_resumed_after_a_release_does_not_walk_the_couch_away(
        room: Callable[..., Probe]) -> None:
    """Found while writing couch_fuzz (its enabled phase): each time tracking started again
    while the tumour was displaced, the baseline was taken where the couch stood, already
    shifted by that displacement, and the displacement was subtracted once more. With the tumour held
    20 mm off, the couch belongs 20 mm off; every release and press of the enable walked it
    another 20 mm."""
    # A 2 s enable timeout: the presses come from this process, which also streams the
    # tumour, and an idle suite's run once held it up past the default 0.5 s mid-tracking;
    # a 2 s tracking timeout for the same stream (0.51 s stale once, beside a model fit).
    probe = room('pps', 'enable_timeout_s:=2.0',
                 'tracking_timeout_s:=2.0')
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    start = probe.joints[-1].copy()
    assert tracking_starts(probe), transitions(probe)
    for k in range(1, 6):  # to 20 mm towards the gantry at 40 mm/s
        tracking(probe, 0.1, (0.0, 0.004 * k, 0.0))
    tumour = (0.0, 0.02, 0.0)
    tracking(probe, 2.5, tumour)
    longitudinal = [float(probe.joints[-1][1] - start[1])]
    for _ in range(2):
        probe.repress()
        assert tracking_starts(probe, position_m=tumour), transitions(probe)
        tracking(probe, 2.5, tumour)
        assert probe.motion_state() == 'tracking', transitions(probe)
        longitudinal.append(float(probe.joints[-1][1] - start[1]))
    shown = ', '.join(f'{1e3 * y:.1f}' for y in longitudinal)
    assert abs(longitudinal[0] + 0.02) < 0.003, f'longitudinal after each press: {shown} mm'
    for y in longitudinal[1:]:
        assert abs(y - longitudinal[0]) < 0.002, f'longitudinal after each press: {shown} mm'
    alive(probe)


def test_a_press_right_after_a_release_is_not_undone_by_the_report_of_that_stop(
        room: Callable[..., Probe]) -> None:
    """Found while writing couch_fuzz (its release and press made the probes above fail two
    runs in three): the release sends the drive a stop; a press while that stop is on its way
    queues a reset behind it, and the drive's report of the stop, arriving meanwhile, was
    followed as a stop of the drive's own, undoing the press."""
    probe = room('pps')
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    for _ in range(10):
        probe.holding = False
        calls = [probe.enable.call_async(SetBool.Request(data=on)) for on in (False, True)]
        assert probe.spin(lambda calls=calls: all(c.done() for c in calls), 10)
        assert calls[1].result().success, calls[1].result().message
        probe.holding = True
        probe.spin(lambda: False, 0.5)  # the drive's reports of the stop arrive
        assert probe.motion_state() == 'idle', transitions(probe)[-4:]
    assert not [t for t in transitions(probe) if 'reports a stop' in t]
    alive(probe)


def test_a_stale_table_top_pose_is_not_taken_for_where_the_couch_is(
        room: Callable[..., Probe]) -> None:
    """Found while writing couch_fuzz (its spoofed table-top poses stamped long ago): the
    controller took any stamp of the couch's state, so an old pose on /couch/table_top_pose
    (a bag played back with its own stamps) became where the couch stood, and tracking
    started about it, 100 mm away. Couch state stamped more than state_timeout_s before the
    newest one (or ahead of the clock) is refused."""
    probe = room('pps')
    spoof = probe.node.create_publisher(PoseStamped, names.TOPIC_TABLE_TOP_POSE, qos.STATE)
    away = np.eye(4)
    away[1, 3] = 0.1
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    start = len(probe.joints)
    began = time.monotonic()
    next_tumour = began
    # The old pose at up to 1 kHz, tumour positions at 10 Hz, for 3 s and until tracking has
    # started (on a busy machine this process sends fewer poses, and the controller's
    # report of the start comes later).
    while time.monotonic() < began + 3.0 or (
            'idle → tracking: tracking started' not in transitions(probe)
            and time.monotonic() < began + 20.0):
        spoof.publish(pose_to_msg(StampedTransform.from_matrix(
            away, probe.now_ns() - 10 * 10**9)))
        probe.spin(lambda: False, 0.001)
        if time.monotonic() >= next_tumour:
            probe.tumour((0.0, 0.0, 0.0))
            next_tumour += 0.1
    assert 'idle → tracking: tracking started' in transitions(probe)
    moved = np.abs(np.array(probe.joints[start:]) - probe.joints[start]).max()
    assert moved < HOLD, f'the couch moved {moved * 1e3:.1f} mm towards the old pose'
    alive(probe)


def set_parameter(probe: Probe, node: str, name: str, value: ParameterValue) -> object:
    """Call ``node``'s set_parameters; the result, or None when no answer came within 15 s
    (3 s once passed unanswered beside two CPU-bound processes; a node that died never
    answers, which the callers also check by the node's still running)."""
    client = probe.node.create_client(SetParameters, f'/{node}/set_parameters')
    assert probe.spin(client.service_is_ready, 10)
    future = client.call_async(SetParameters.Request(
        parameters=[Parameter(name=name, value=value)]))
    probe.spin(future.done, 15.0)
    return future.result().results[0] if future.done() else None


def test_a_parameter_value_of_an_unknown_type_leaves_the_nodes_running(
        room: Callable[..., Probe]) -> None:
    """Found by couch_fuzz: rclpy's parameter service raised ValueError for a ParameterValue
    type it does not know, in the executor, and the node died."""
    probe = room('pps')
    for node in ('couch_plant', 'couch_controller'):
        result = set_parameter(probe, node, 'max_command_age_s',
                               ParameterValue(type=200, double_value=1.0))
        assert result is not None and not result.successful
        assert 'max_command_age_s: a value of type 200' in result.reason, result.reason
    probe.spin(lambda: False, 1.0)
    alive(probe)


def test_use_sim_time_is_not_changed_at_run_time(room: Callable[..., Probe]) -> None:
    """Found by couch_fuzz: use_sim_time (rclpy's own parameter) changed at run time made the
    controller's clock wait for /clock, and its timers stopped: no control loop, no enable or
    state watchdog, no diagnostics."""
    probe = room('pps')
    result = set_parameter(probe, 'couch_controller', 'use_sim_time',
                           ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=True))
    seen = len(probe.diagnostics)
    probe.spin(lambda: False, 2.5)
    reports = [s for s in probe.diagnostics[seen:] if s.name == StatusName.MOTION]
    assert reports, 'the controller stopped reporting (its timers stopped)'
    assert result is not None and not result.successful
    alive(probe)
