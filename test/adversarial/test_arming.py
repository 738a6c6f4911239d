"""Only the operator's controller moves the couch (issue 30): each case of the probe that found
the drive obeying anyone, replayed in its own processes.

The couch is the PPS plant (its servo rests exactly where it is held, so "must not move" is
a bound of 1 µm on its own joint states), beside the operator's controller, which nobody
enables unless the test says so. The observer believes only the plant's joint states: it
checks that the plant is the one publisher on /couch/joint_states.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool

from couch_interfaces import names, qos
from couch_interfaces.arming import Arm, create_key
from couch_interfaces.conversions import (
    JointSample,
    StampedTransform,
    joint_state_to_msg,
    pose_to_msg,
)
from couch_interfaces.drive_arm import ROOM_KEY_VAR, arm_to_msg, read_room_key
from couch_interfaces.processes import NodeProcess
from couch_kinematics.poses import pose_from_correction

if TYPE_CHECKING:
    from conftest import Probe  # test/conftest.py

#: Largest motion allowed where the couch must hold, m or rad: none. The PPS servo at rest
#: holds its joints exactly (0.0 in every run of these tests); the issue's target is 0 µm.
HOLD = 0.0
#: After a move the servo still settles by nanometres (6 nm seen 1 s after a correction,
#: 0.24 µm after a stopped one): the bound there, m or rad.
SETTLING = 1e-6
PPS = names.joint_names('pps')


def only_the_plant_publishes_joint_states(probe: Probe) -> None:
    publishers = probe.node.get_publishers_info_by_topic(names.TOPIC_JOINT_STATES)
    assert [p.node_name for p in publishers] == ['couch_plant'], publishers


def plant_value(probe: Probe, key: str) -> int:
    status = probe.diagnostic('couch_plant')
    return 0 if status is None else int(status.values.get(key, '0'))


def alive(probe: Probe) -> None:
    for name, process in probe.processes.items():
        assert process.returncode is None, f'{name} died:\n{process.output()}'


def publish_for(probe: Probe, seconds: float, send: Callable[[], object],
                rate_hz: float = 50.0) -> int:
    """Call ``send`` at ``rate_hz`` for ``seconds``, spinning between; how often it was."""
    end = time.monotonic() + seconds
    count = 0
    while time.monotonic() < end:
        send()
        count += 1
        probe.spin(lambda: False, 1.0 / rate_hz)
    return count


def two_mm_setpoint(probe: Probe) -> JointState:
    here = probe.joints[-1].copy()
    here[2] += 0.002  # vertical +2 mm
    return joint_state_to_msg(JointSample(PPS, here, stamp_ns=probe.now_ns()))


def two_mm_up(probe: Probe) -> PoseStamped:
    return pose_to_msg(StampedTransform.from_matrix(
        pose_from_correction([0.0, 0.0, 0.002], [0, 0, 0]), probe.now_ns()))


def test_a_stray_publisher_moves_nothing_while_nobody_holds_the_enable(
        room: Callable[..., Probe]) -> None:
    """A stray setpoint (+2 mm) and pose reference (+2 mm z), the controller running and
    disabled: refused as unarmed, counted, and the couch holds."""
    probe = room('pps')
    start = len(probe.joints)
    setpoints = probe.node.create_publisher(JointState, names.TOPIC_SETPOINT, qos.COMMAND)
    poses = probe.node.create_publisher(PoseStamped, names.TOPIC_REFERENCE_POSE, qos.COMMAND)
    assert probe.spin(lambda: setpoints.get_subscription_count() > 0
                      and poses.get_subscription_count() > 0, 10)
    sent = publish_for(probe, 1.5, lambda: (setpoints.publish(two_mm_setpoint(probe)),
                                            poses.publish(two_mm_up(probe))))
    assert probe.spin(lambda: plant_value(probe, 'commands_refused_unarmed') >= 2 * sent, 5), \
        (sent, probe.diagnostic('couch_plant'))
    only_the_plant_publishes_joint_states(probe)
    assert probe.moved_since(start) <= HOLD
    status = probe.diagnostic('couch_plant')
    assert status is not None and 'not armed' in status.values['last_refusal'], status
    alive(probe)


def test_a_stray_publisher_beside_an_armed_controller_stops_the_drive_following(
        room: Callable[..., Probe]) -> None:
    """With the operator's enable held (the drive armed), a stray publisher's +2 mm is not
    followed: the drive follows nothing while a publisher it cannot tell from the
    controller's is on the topic, and names it."""
    probe = room('pps')
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    assert probe.spin(lambda: probe.diagnostic('couch_plant') is not None and probe.diagnostic(
        'couch_plant').values.get('armed') == 'true', 5)
    start = len(probe.joints)
    setpoints = probe.node.create_publisher(JointState, names.TOPIC_SETPOINT, qos.COMMAND)
    assert probe.spin(lambda: setpoints.get_subscription_count() > 0, 10)
    sent = publish_for(probe, 1.5, lambda: setpoints.publish(two_mm_setpoint(probe)))
    # Every one refused: for its publisher, or, where this process's hold lapsed on a loaded
    # machine and the drive was unarmed meanwhile (7 of them once), as unarmed.
    assert probe.spin(lambda: plant_value(probe, 'commands_refused_foreign')
                      + plant_value(probe, 'commands_refused_unarmed') >= sent, 5), \
        (sent, probe.diagnostic('couch_plant'))
    status = probe.diagnostic('couch_plant')
    assert status is not None and plant_value(probe, 'commands_refused_foreign') > 0, status
    assert ('couch_test_probe' in status.values['last_refusal']
            or 'not armed' in status.values['last_refusal']), status
    only_the_plant_publishes_joint_states(probe)
    assert probe.moved_since(start) <= HOLD
    alive(probe)


def test_an_old_setpoint_after_a_loosening_parameter_change_moves_nothing(
        room: Callable[..., Probe], arm_drives: Callable[..., object]) -> None:
    """max_command_age_s := 1e9 is refused at run time; a setpoint stamped an hour ago is then
    refused as stale, even from a holder of the room key that armed the drive for it, and
    the couch holds."""
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    probe = room('pps')
    client = probe.node.create_client(SetParameters, '/couch_plant/set_parameters')
    assert probe.spin(client.service_is_ready, 10)
    request = SetParameters.Request(parameters=[Parameter(
        name='max_command_age_s',
        value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=1e9))])
    future = client.call_async(request)
    assert probe.spin(future.done, 10)
    result = future.result().results[0]
    assert not result.successful and 'only be lowered' in result.reason, result
    start = len(probe.joints)
    setpoints = probe.node.create_publisher(JointState, names.TOPIC_SETPOINT, qos.COMMAND)
    assert probe.spin(lambda: setpoints.get_subscription_count() > 0, 10)
    arm_drives(probe.node, setpoints)
    here = probe.joints[-1].copy()
    here[2] += 0.001
    old = joint_state_to_msg(JointSample(PPS, here, stamp_ns=probe.now_ns() - 3600 * 10**9))
    publish_for(probe, 1.0, lambda: setpoints.publish(old))
    assert probe.spin(lambda: plant_value(probe, 'refused_commands') >= 10, 5)
    # Refused for its age, which is checked before the arm (this process's arms may lapse
    # on a loaded machine: it runs at the default policy).
    status = probe.diagnostic('couch_plant')
    assert status is not None and 'old' in status.values['last_refusal'], status
    assert probe.moved_since(start) <= HOLD
    alive(probe)


def second_controller(suite_process: Callable[..., NodeProcess],
                      env: dict[str, str] | None = None, name: str = '') -> NodeProcess:
    """Another couch_controller whose operator's services are its own (/second/...), as an
    engineer testing a pendant would start one; ``name`` renames its node.

    With the rooms' 2 s enable timeout (conftest's ``PROBE_ENABLE_TIMEOUT_S``): its pendant is
    this test process, at the default policy, and a lapse of its hold (refused until a
    false) once left it sending no arms at all."""
    args = ['--ros-args', '-p', 'model:=pps', '-p', 'enable_timeout_s:=2.0']
    if name:
        args += ['-r', f'__node:={name}']
    for service in ('enable', 'stop', 'estop', 'reset'):
        args += ['-r', f'/couch/{service}:=/second/{service}']
    return suite_process('couch_controller', 'couch_controller', *args, env=env)


@pytest.mark.long
def test_a_second_controller_without_the_room_key_moves_nothing(
        room: Callable[..., Probe], suite_process: Callable[..., NodeProcess],
        tmp_path: Path) -> None:
    """A second controller, with a key of its own and its own pendant held, the operator's
    controller never enabled: its arms are refused as forged, and a correction it plans
    moves nothing."""
    probe = room('pps')
    env = dict(os.environ)
    env[ROOM_KEY_VAR] = str(tmp_path / 'another_key')  # made on its first use
    other = second_controller(suite_process, env=env, name='couch_controller_2')
    pendant = probe.node.create_client(SetBool, '/second/enable')
    assert probe.spin(pendant.service_is_ready, 30), other.output()
    start = len(probe.joints)

    def hold() -> bool:
        pendant.call_async(SetBool.Request(data=True))
        return False
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        hold()
        probe.spin(lambda: False, 0.1)
    probe.request(pose_from_correction([0.0, 0.0, 0.003], [0, 0, 0]))
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        hold()
        probe.spin(lambda: False, 0.1)
    # Held on until the plant has refused ten (on a loaded machine the second controller
    # was slow to send them, and a hold let go lapses its enable).
    last_hold = [time.monotonic()]

    def refused_ten() -> bool:
        if time.monotonic() - last_hold[0] > 0.1:
            hold()
            last_hold[0] = time.monotonic()
        return plant_value(probe, 'arms_refused.forged') >= 10
    assert probe.spin(refused_ten, 20), probe.diagnostic('couch_plant')
    only_the_plant_publishes_joint_states(probe)
    assert probe.moved_since(start) <= HOLD
    alive(probe)
    assert other.returncode is None, other.output()


@pytest.mark.long
def test_a_second_controller_of_the_same_name_keeps_both_from_moving(
        room: Callable[..., Probe], suite_process: Callable[..., NodeProcess]) -> None:
    """Two controllers named /couch_controller: the second refuses to start, or (when it
    could not see the first yet) both refuse to enable; one request moves nothing."""
    probe = room('pps')
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    other = second_controller(suite_process)
    refused = False
    answers: list[str] = []

    def conflict() -> bool:
        nonlocal refused
        if other.returncode is not None:
            return True
        response = probe.press(True)
        answers.append(response.message)
        refused = not response.success and 'nodes named /couch_controller' in response.message
        return refused
    probe.holding = False
    # Up first (on a loaded machine its imports took longer than the 20 s given to the
    # conflict once, and it had printed nothing), then the conflict found within 20 s.
    assert probe.spin(lambda: other.returncode is not None
                      or 'discovery range' in other.output(), 60), other.output()
    assert probe.spin(conflict, 20), (answers[-3:], other.output())
    if other.returncode is not None:
        # It saw the first's publishers under its name at start and never ran: the operator's
        # controller is then the one commander, and may go on.
        assert other.returncode == 2 and 'another node of that name' in other.output(), \
            other.output()
        return
    # Both run: neither enables, and a request moves nothing.
    assert refused
    start = len(probe.joints)
    probe.request(pose_from_correction([0.0, 0.0, 0.003], [0, 0, 0]))
    probe.spin(lambda: False, 2.0)
    assert probe.moved_since(start) <= HOLD


@pytest.mark.long
def test_replayed_arms_and_setpoints_of_a_recorded_room_move_nothing(
        room: Callable[..., Probe], suite_process: Callable[..., NodeProcess],
        tmp_path: Path) -> None:
    """A room's bag (its arms and setpoints, recorded while the enable was held) replayed with
    restamping into a running plant, with nobody holding the enable: the recorded arms have
    expired (their expiry is inside their code), so nothing is followed."""
    bag = tmp_path / 'bag'
    probe = room('pps')
    recorder = suite_process('couch_sim', 'couch_record', '--ros-args', '-p', f'output:={bag}')
    assert probe.spin(lambda: all(f'recording {t} ' in recorder.output() for t in (
        names.TOPIC_DRIVE_ARM, names.TOPIC_SETPOINT)) or recorder.returncode is not None,
                      60), recorder.output()  # 20 s once passed on a loaded machine, no line yet
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    stamp = probe.request(pose_from_correction([0.0, 0.0, 0.003], [0, 0, 0]))
    probe.result(stamp, ('settled',), 30)
    probe.holding = False
    probe.press(False)
    probe.spin(lambda: False, 0.5)
    os.kill(recorder.pid, signal.SIGINT)
    assert recorder.wait(timeout_s=30) == 0, recorder.output()
    # Nobody holds the enable now; the couch rests where the correction left it.
    assert probe.spin(lambda: probe.diagnostic('couch_plant') is not None and probe.diagnostic(
        'couch_plant').values.get('armed') == 'false', 5)
    start = len(probe.joints)
    taken = plant_value(probe, 'arms_taken')
    played = ','.join(f"'{t}'" for t in (names.TOPIC_SETPOINT, names.TOPIC_REFERENCE_POSE,
                                          names.TOPIC_DRIVE_ARM))
    replay = suite_process('couch_sim', 'couch_replay', '--ros-args', '-p', f'bag:={bag}',
                           '-p', f'topics:=[{played}]', '-p', 'restamp:=true',
                           '-p', 'min_subscribers:=1')
    assert replay.wait(timeout_s=60) == 0, replay.output()
    probe.spin(lambda: False, 0.5)
    only_the_plant_publishes_joint_states(probe)
    moved = probe.moved_since(start)
    assert moved <= SETTLING, f'the replay moved the couch {moved * 1e3:.3f} mm'
    # The plant reports its counts once a second: the report after the replay may be on its
    # way (a loaded bare-clone run read the one before: 0).
    assert probe.spin(lambda: plant_value(probe, 'arms_refused.expired') >= 10, 5), \
        probe.diagnostic('couch_plant')
    assert plant_value(probe, 'arms_taken') == taken, probe.diagnostic('couch_plant')
    alive(probe)


def test_a_live_arm_sent_again_and_a_forged_one_arm_nothing(
        room: Callable[..., Probe], suite_process: Callable[..., NodeProcess],
        tmp_path: Path) -> None:
    """An arm captured off the graph and sent again at once (within its life: its counter
    is not above the last), changed (its code no longer matches) or made under another key:
    none arms the drive."""
    probe = room('pps')
    node = probe.node
    captured: list[DiagnosticStatus] = []
    node.create_subscription(DiagnosticStatus, names.TOPIC_DRIVE_ARM, captured.append,
                             qos.COMMAND)
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle' and len(captured) > 3, 10)
    probe.holding = False
    probe.press(False)
    assert probe.spin(lambda: probe.diagnostic('couch_plant') is not None and probe.diagnostic(
        'couch_plant').values.get('armed') == 'false', 5)
    live = captured[-2]
    arm = Arm.parse(live.name, live.message, {kv.key: kv.value for kv in live.values})
    create_key(tmp_path / 'k')
    forged = Arm(arm.drives, arm.controller, arm.session, arm.counter + 1000,
                 time.time_ns() + 50_000_000, arm.publishers, True, arm.press + 1)
    attacker = node.create_publisher(DiagnosticStatus, names.TOPIC_DRIVE_ARM, qos.COMMAND)
    assert probe.spin(lambda: attacker.get_subscription_count() > 0, 10)
    before = plant_value(probe, 'arms_refused')
    attacker.publish(live)  # the same arm again: expired by now, and its counter is old
    attacker.publish(arm_to_msg(Arm(**{**forged.__dict__, 'mac': arm.mac})))  # changed
    attacker.publish(arm_to_msg(forged.signed(read_room_key(str(tmp_path / 'k')))))
    assert probe.spin(lambda: plant_value(probe, 'arms_refused') >= before + 3, 5)
    status = probe.diagnostic('couch_plant')
    assert status is not None and status.values['armed'] == 'false', status
    assert plant_value(probe, 'arms_refused.forged') >= 2, status
    alive(probe)


@pytest.mark.long
def test_a_stalled_controller_leaves_the_couch_braked_and_it_does_not_carry_on(
        room: Callable[..., Probe]) -> None:
    """The controller frozen (SIGSTOP) mid-correction: its arm ends within 0.1 s and the
    couch brakes to rest; resumed (SIGCONT), it cannot carry on without a new press."""
    probe = room('pps', 'following_error_m:=0.05')
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    stamp = probe.request(pose_from_correction([0.0, 0.06, 0.0], [0, 0, 0]))
    probe.result(stamp, ('accepted',))
    probe.spin(lambda: False, 0.8)
    controller = probe.processes['controller']
    os.kill(controller.pid, signal.SIGSTOP)
    try:
        stopped_at = len(probe.joints)
        probe.spin(lambda: False, 3.0)
        window = np.array(probe.joints[stopped_at:])
        assert np.abs(window[-1] - window[-20]).max() < 1e-6, 'the couch did not come to rest'
        rest = len(probe.joints)
    finally:
        os.kill(controller.pid, signal.SIGCONT)
    probe.spin(lambda: False, 2.0)  # the enable refreshed all along by the probe
    moved = probe.moved_since(rest)
    assert moved <= SETTLING, f'the couch carried on by {moved * 1e3:.3f} mm after the stall'
    status = probe.diagnostic('couch_plant')
    assert status is not None and int(status.values.get('arm_lapses', '0')) >= 1, status


def test_a_second_controller_with_the_key_cannot_enable_beside_the_armed_one(
        room: Callable[..., Probe], suite_process: Callable[..., NodeProcess]) -> None:
    """One commander: the operator's controller holds the drive; a second controller (with
    the room key, another name) sees its arms and refuses its own pendant with the reason,
    and the drive refuses any arm of it while the holder's lives."""
    probe = room('pps')
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    other = second_controller(suite_process, name='couch_controller_2')
    pendant = probe.node.create_client(SetBool, '/second/enable')
    assert probe.spin(pendant.service_is_ready, 30), other.output()
    answer: list[SetBool.Response] = []

    def refused() -> bool:
        future = pendant.call_async(SetBool.Request(data=True))
        probe.spin(future.done, 5)
        answer.append(future.result())
        # (At first it may refuse for want of couch state, before it saw the arms.)
        return not answer[-1].success and 'armed by another' in answer[-1].message
    assert probe.spin(refused, 10), answer
    assert all(not a.success for a in answer), answer  # never enabled, not for a moment
    assert 'armed by another controller (/couch_controller#' in answer[-1].message, answer[-1]
    status = probe.diagnostic('couch_plant')
    assert status is not None and status.values['armed_by'].startswith('/couch_controller#')
    alive(probe)
    assert other.returncode is None, other.output()


@pytest.mark.parametrize('executable', [('couch_sim', 'couch_plant'),
                                        ('couch_sim', 'couch_ideal_plant'),
                                        ('couch_controller', 'couch_controller')])
def test_a_node_refuses_to_start_on_a_room_key_others_can_read(
        suite_process: Callable[..., NodeProcess], tmp_path: Path,
        executable: tuple[str, str]) -> None:
    key = tmp_path / 'room_key'
    create_key(key)
    os.chmod(key, 0o644)
    node = suite_process(*executable, '--ros-args', '-p', f'room_key_file:={key}')
    assert node.wait(timeout_s=60) == 2, node.output()
    assert 'has mode 0644: others can read or change it' in node.output(), node.output()


def test_a_drive_stop_and_reset_back_to_back_brake_within_the_limits(
        room: Callable[..., Probe]) -> None:
    """The probe's case: a drive stop and a drive reset back to back at speed halted the
    hexapod at 626 mm/s² against its 72.93 mm/s². Measured on the plant's own joint states
    (velocities, and stamps in simulated time: no load can bend them)."""
    from std_srvs.srv import Trigger

    from couch_kinematics.models import load_model

    probe = room('hexapod', 'following_error_m:=0.05')
    samples: list[tuple[int, np.ndarray]] = []
    probe.node.create_subscription(JointState, names.TOPIC_JOINT_STATES, lambda m: samples.append(
        (m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, np.array(m.velocity))), qos.STATE)
    stop = probe.node.create_client(Trigger, names.SERVICE_DRIVE_STOP)
    reset = probe.node.create_client(Trigger, names.SERVICE_DRIVE_RESET)
    probe.holding = True
    assert probe.spin(lambda: probe.motion_state() == 'idle', 10)
    stamp = probe.request(pose_from_correction([0.0, 0.03, 0.0], [0, 0, 0]))
    probe.result(stamp, ('accepted',))
    assert probe.spin(lambda: len(samples) > 2 and np.abs(samples[-1][1]).max() > 0.015, 10)
    start = len(samples)
    stop.call_async(Trigger.Request())
    reset.call_async(Trigger.Request())
    probe.spin(lambda: False, 1.5)
    window = samples[start - 1:]
    t = np.array([s for s, _ in window], dtype=float) * 1e-9
    v = np.array([q for _, q in window])
    against = -np.sign(v[:-1]) * np.diff(v, axis=0) / np.diff(t)[:, None]
    limits = np.asarray(load_model('hexapod').acceleration_limits, dtype=float)
    peak = float(np.max(np.max(against, axis=0) / limits))
    assert peak <= 1.1, f'braked at {peak:.2f} x the legs\' acceleration limit'
    assert np.abs(v[-1]).max() < 0.005, 'still moving 1.5 s after the stop'
