"""couch_fuzz: its seeded plans really are bad input, and the short form passes.

The plan tests run without ROS: each generated message is built as couch_fuzz builds it and
given to the contract's decoders (with the receiver's clock), the controller's tumour gate
and correction planner, the couch model's limits, the nodes' parameter specs and the
drive's arm guard, exactly as the receiving node would, and each one must be refused. The
last tests run the tool against the plant node and the controller, and against a couch that
something else moves.
"""

from __future__ import annotations

import json
import math
import re
import secrets
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

from couch_controller.controller_node import PARAMETERS as CONTROLLER_PARAMETERS
from couch_controller.correction import CorrectionPlanner, CorrectionRejected
from couch_controller.plausibility import PoseCrossCheck, StateCheck
from couch_controller.tumour_input import TumourGate
from couch_interfaces import names
from couch_interfaces.arming import ARM_LIFETIME_NS, FIELDS, Arm, ArmGuard, ArmSigner
from couch_interfaces.conversions import (
    JointSample,
    joint_state_from_msg,
    joint_state_to_msg,
    point_from_msg,
    pose_from_msg,
    status_from_msg,
    transform_from_msg,
)
from couch_interfaces.drive_arm import MAX_ARM_VALUES, arm_to_msg
from couch_interfaces.environment import suite_environment
from couch_interfaces.errors import ContractError
from couch_interfaces.params import check_tightening, check_value
from couch_interfaces.processes import find_executable
from couch_kinematics.errors import KinematicsError
from couch_kinematics.models import load_model
from couch_sim.plant.core import PlantParameters
from couch_sim.plant.node import PARAMETERS as PLANT_PARAMETERS
from couch_sim.room.fuzz import OutputScanner, PhaseWatch, arm_message, main, to_message
from couch_sim.room.fuzz_inputs import (
    ALL_KINDS,
    ARM_REFUSALS,
    BAD_MESSAGE_KINDS,
    COMMAND_CHANNELS,
    KINDS,
    KNOWN_FAILURES,
    LOOSENING_VALUES,
    OPERATOR_CONTROLLER,
    OTHER_DRIVES,
    PARAMETER_NOT_SET,
    STOPPING_REPORTS,
    ArmMessage,
    ArmSigning,
    Channel,
    Diagnostics,
    FuzzInput,
    InputPlanner,
    ParameterChange,
    Phase,
    Rates,
    Stamp,
    StampBase,
    channel_of,
    count_kinds,
    publisher_windows,
    time_fields,
)

if TYPE_CHECKING:
    from conftest import Probe  # test/conftest.py

#: The receiver's clock in the offline replay of a plan, ns (an arbitrary recent epoch).
T0_NS = 1_800_000_000 * 10**9
SPECS = {'couch_plant': {s.name: s for s in PLANT_PARAMETERS},
         'couch_controller': {s.name: s for s in CONTROLLER_PARAMETERS}}


def planner(model: str = 'pps', seed: int = 1, **kwargs: object) -> InputPlanner:
    return InputPlanner(seed, load_model(model), **kwargs)


def replay(plan: list[FuzzInput]) -> list[tuple[FuzzInput, object, int]]:
    """(input, message, receiver's clock in ns) for every message of a plan, each sent and
    received at its planned time."""
    sent: dict[int, int] = {}
    out = []
    for item in plan:
        if item.stamp is None or item.channel is Channel.ARM:  # arms: see arm_offers
            continue
        now_ns = T0_NS + int(item.t_s * 1e9)
        msg, sent[item.index] = to_message(item, item.stamp.resolve(now_ns, sent))
        out.append((item, msg, now_ns))
    return out


# ------------------------------------------------------------------ the plan itself


def test_every_kind_is_produced_in_the_two_phases() -> None:
    fuzz = planner(include_known_failures=True)
    seen = set(count_kinds(fuzz.plan(Phase.DISABLED, 60.0))) | set(
        count_kinds(fuzz.plan(Phase.ENABLED, 60.0)))
    assert seen == set(ALL_KINDS)
    assert {channel_of(k) for k in seen} == set(Channel)


def test_the_inputs_that_once_killed_a_node_are_sent_by_default() -> None:
    kinds = set(count_kinds(planner().plan(Phase.ENABLED, 60.0)))
    assert {'parameters.unknown_type', 'parameters.use_sim_time'} <= kinds
    assert not kinds & set(KNOWN_FAILURES)


def test_a_known_failure_is_left_out_unless_asked_for(monkeypatch: pytest.MonkeyPatch) -> None:
    import couch_sim.room.fuzz_inputs

    monkeypatch.setattr(couch_sim.room.fuzz_inputs, 'KNOWN_FAILURES',
                        {'parameters.use_sim_time': 'a finding not fixed yet'})
    left_out = planner()
    assert 'parameters.use_sim_time' not in count_kinds(left_out.plan(Phase.ENABLED, 60.0))
    assert left_out.skipped == {'parameters.use_sim_time': 'a finding not fixed yet'}
    assert 'parameters.use_sim_time' in count_kinds(
        planner(include_known_failures=True).plan(Phase.ENABLED, 60.0))


@pytest.mark.parametrize('model', ['pps', 'hexapod', 'tilt_roll'])
def test_a_seed_gives_the_same_plan_and_another_seed_another(model: str) -> None:
    # Compared as text: a NaN is not equal to itself.
    first = repr(planner(model, 7).plan(Phase.ENABLED, 5.0))
    assert first == repr(planner(model, 7).plan(Phase.ENABLED, 5.0))
    assert first != repr(planner(model, 8).plan(Phase.ENABLED, 5.0))
    assert first != repr(planner(model, 7).plan(Phase.DISABLED, 5.0))


def test_a_plan_is_in_time_order_and_refers_only_to_earlier_inputs() -> None:
    plan = planner().plan(Phase.ENABLED, 20.0)
    assert [item.index for item in plan] == list(range(len(plan)))
    assert all(a.t_s <= b.t_s for a, b in zip(plan, plan[1:]))
    assert all(0.0 <= item.t_s < 20.0 + 0.06 for item in plan)
    for item in plan:
        if item.stamp is not None and item.stamp.base is StampBase.INPUT:
            assert 0 <= item.stamp.ref < item.index


def test_the_disabled_phase_never_presses_the_enable() -> None:
    kinds = count_kinds(planner(include_known_failures=True).plan(Phase.DISABLED, 60.0))
    assert 'call.enable_false' in kinds
    assert 'call.enable_true' not in kinds
    assert not [k for k in kinds if k.startswith('operator.')]


def test_the_enabled_phase_presses_the_enable_first_and_lets_go_now_and_then() -> None:
    plan = planner().plan(Phase.ENABLED, 30.0)
    assert [item.kind for item in plan[:2]] == ['operator.reset', 'operator.press']
    operator = [item.kind for item in plan if item.channel is Channel.OPERATOR][2:]
    assert operator and operator == ['operator.release', 'operator.press'] * (len(operator) // 2)


def test_bursts_come_at_1_khz() -> None:
    plan = planner().plan(Phase.DISABLED, 60.0)
    bursts: dict[int, list[FuzzInput]] = {}
    for item in plan:
        if item.burst:
            bursts.setdefault(item.burst, []).append(item)
    assert len(bursts) >= 3
    spoofs = (Channel.TUMOUR, Channel.TABLE_TOP_POSE, Channel.JOINT_STATES)
    for items in bursts.values():
        assert 10 <= len(items) <= 50
        assert len({item.channel for item in items}) == 1 and items[0].channel in spoofs
        assert np.allclose(np.diff([item.t_s for item in items]), 0.001)
    assert Channel.TUMOUR in {items[0].channel for items in bursts.values()}


def test_a_burst_of_old_table_top_poses_follows_every_other_press() -> None:
    plan = planner().plan(Phase.ENABLED, 60.0)
    presses = [item.t_s for item in plan if item.kind == 'operator.press'][1:]
    after = [item for item in plan if item.burst and item.channel is Channel.TABLE_TOP_POSE
             and any(0.0 <= item.t_s - t < 0.2 for t in presses)]
    assert after and all(item.kind in ('table_top_pose.stale', 'table_top_pose.future')
                         for item in after)


def test_in_the_enabled_phase_the_commands_come_in_bursts_between_which_the_couch_tracks(
) -> None:
    """The fuzzer's command publishers are on the graph only around its bursts of setpoints
    and references (while one is, the drive follows nothing); in the disabled phase they
    are there nearly all the time."""
    for phase, most in ((Phase.ENABLED, 0.25), (Phase.DISABLED, None)):
        plan = planner().plan(phase, 60.0)
        windows = publisher_windows(plan, 0.2, 0.05)
        assert set(windows) == set(COMMAND_CHANNELS)
        covered = sum(b - a for spans in windows.values() for a, b in spans) / 60.0
        for channel, spans in windows.items():
            assert all(a < b <= c for (a, b), (c, _) in zip(spans, spans[1:]))
            for item in plan:
                if item.channel is channel:
                    assert any(a + 0.2 <= item.t_s <= b - 0.05 for a, b in spans)
        if most is not None:
            assert covered < most, covered
            commands = [item for item in plan if item.channel in COMMAND_CHANNELS]
            assert commands and all(item.burst for item in commands)
        else:
            assert covered > 1.5


def test_publisher_windows_merge_what_overlaps() -> None:
    inputs = [FuzzInput(i, t, 'setpoint.nan') for i, t in enumerate([1.0, 1.1, 2.0])]
    assert publisher_windows(inputs, 0.2, 0.05) == {
        Channel.SETPOINT: [(0.8, 1.1500000000000001), (1.8, 2.05)], Channel.REFERENCE: []}


def test_the_second_controller_is_held_a_while_now_and_then_and_one_of_the_same_name_starts(
) -> None:
    for phase in Phase:
        plan = planner().plan(phase, 60.0)
        second = [item for item in plan if item.channel is Channel.SECOND_CONTROLLER]
        same = [item for item in second if item.kind == 'second_controller.same_name']
        assert len(same) == 1 and 0.15 * 60.0 <= same[0].t_s <= 0.5 * 60.0
        held = [item for item in second if item not in same]
        assert len(held) >= 10
        kinds = [item.kind for item in held]
        assert kinds == ['second_controller.press', 'second_controller.release'] * (len(held) // 2)
        for press, release in zip(held[::2], held[1::2]):
            assert 0.5 <= release.t_s - press.t_s <= 2.5


def test_counts_of_setpoint_entries_reach_from_0_to_10_000() -> None:
    plan = planner().plan(Phase.DISABLED, 60.0)
    counts = {len(item.payload.position) for item in plan
              if item.kind in ('setpoint.count', 'setpoint.position_length')}
    assert 0 in counts and max(counts) > 1000 and 6 not in counts


# ------------------------------------------------------------------ every input is refused


def refused_by_the_receiver(item: FuzzInput, msg: object, now_ns: int, fuzz: InputPlanner,
                            correction_planner: CorrectionPlanner) -> bool:
    """Whether the node that receives ``msg`` refuses it, as that node checks it."""
    kinematics = fuzz.kinematics
    channel = item.channel
    try:
        if channel is Channel.REQUEST:
            request = transform_from_msg(msg, now_ns=now_ns, max_age_s=0.5)
            correction_planner.plan(request.matrix, fuzz.start_pose, fuzz.start_joints, 0.0)
        elif channel is Channel.SETPOINT:
            sample = joint_state_from_msg(msg, expected_names=kinematics.joint_names,
                                          now_ns=now_ns, max_age_s=0.5)
            kinematics.check_joints(sample.position)
        elif channel is Channel.REFERENCE:
            kinematics.inverse(pose_from_msg(msg, now_ns=now_ns, max_age_s=0.5).matrix)
        elif channel is Channel.JOINT_STATES:
            sample = joint_state_from_msg(msg, expected_names=kinematics.joint_names,
                                          now_ns=now_ns, max_age_s=0.5)
            # As the controller believes states: after the couch's own, at rest at the start
            # for 0.2 s, stamped up to 10 ms before it (couch_controller.plausibility).
            check = StateCheck(kinematics.joint_names, kinematics.joint_units,
                               kinematics.velocity_limits, kinematics.acceleration_limits)
            for k in range(21, 0, -1):
                check.offer(fuzz.start_joints, sample.stamp_ns - k * 10_000_000)
            return not check.offer(sample.position, sample.stamp_ns).accepted
        elif channel is Channel.TABLE_TOP_POSE:
            pose = pose_from_msg(msg, now_ns=now_ns, max_age_s=0.5)
            poses = PoseCrossCheck(kinematics.forward)
            poses.joints(pose.stamp_ns, fuzz.start_joints)
            verdicts = poses.pose(pose.stamp_ns, pose.matrix)
            return bool(verdicts) and not verdicts[0].accepted
        elif channel is Channel.DIAGNOSTICS:
            for status in msg.status:
                status_from_msg(status)
        else:
            raise AssertionError(item.kind)
    except (ContractError, CorrectionRejected, KinematicsError):
        return True
    return False


@pytest.mark.filterwarnings('ignore:overflow encountered:RuntimeWarning')  # |1e308 m|
@pytest.mark.parametrize('model', ['pps', 'hexapod', 'tilt_roll'])
@pytest.mark.parametrize('phase', list(Phase))
def test_every_bad_message_is_refused_by_its_receiver(model: str, phase: Phase) -> None:
    fuzz = planner(model, seed=3)
    limits = PlantParameters.load(None, model)
    correction_planner = CorrectionPlanner(fuzz.kinematics, limits.speed_limit,
                                           limits.accel_limit)
    checked: dict[str, int] = {}
    for item, msg, now_ns in replay(fuzz.plan(phase, 40.0)):
        if item.kind not in BAD_MESSAGE_KINDS or item.channel is Channel.TUMOUR:
            continue
        assert refused_by_the_receiver(item, msg, now_ns, fuzz, correction_planner), \
            (item.kind, msg)
        checked[item.kind] = checked.get(item.kind, 0) + 1
    expected = {k for k in BAD_MESSAGE_KINDS if not k.startswith(('tumour.', 'arm.'))}
    assert set(checked) == expected


def offer(guard: ArmGuard, msg: object, now_ns: int) -> tuple[bool, str]:
    """An arm's status given to a drive's guard as couch_interfaces.drive_arm.DriveGate
    gives it."""
    if len(msg.values) > MAX_ARM_VALUES:
        guard.refused['malformed'] = guard.refused.get('malformed', 0) + 1
        return False, 'too many values'
    values = {kv.key: kv.value for kv in msg.values if kv.key in FIELDS}
    return guard.offer_fields(msg.name, msg.message, values, now_ns)


@pytest.mark.parametrize('phase', list(Phase))
def test_every_arm_is_refused_by_the_drive_under_its_kind(phase: Phase) -> None:
    """Through one drive's guard, in the order they are sent. In the enabled phase the
    operator's controller arms the drive every 20 ms and the fuzzer captures its arms (a
    replay is the last one, 0 to 20 ms old, or older after a gap); in the disabled phase
    there is nothing to replay, and a replay is left out."""
    room_key, fuzzer_key = secrets.token_bytes(32), secrets.token_bytes(32)
    guard = ArmGuard(room_key, 'couch_plant')
    operator = ArmSigner(room_key, OPERATOR_CONTROLLER, secrets.token_hex(16))
    captured: tuple[Arm, object] | None = None
    next_arm_ns, press = T0_NS, 1
    refused: dict[str, int] = {}
    skipped = 0
    rng = np.random.default_rng(4)
    for item in planner(seed=3).plan(phase, 40.0):
        now_ns = T0_NS + int(item.t_s * 1e9)
        if phase is Phase.ENABLED:
            # The controller's arms up to now; now and then the enable is let go of for
            # 0.3 s (and pressed again: a new press).
            while next_arm_ns <= now_ns:
                arm = operator.make(names.DRIVE_NODES, next_arm_ns, ('ab' * 16,), press=press)
                assert offer(guard, arm_to_msg(arm), next_arm_ns)[0]
                captured = (arm, arm_to_msg(arm))
                if rng.random() < 0.98:
                    next_arm_ns += 20_000_000
                else:
                    next_arm_ns, press = next_arm_ns + 300_000_000, press + 1
        if item.channel is not Channel.ARM:
            continue
        assert isinstance(item.payload, ArmMessage)
        msg = arm_message(item.payload, now_ns, fuzzer_key, room_key, captured)
        if msg is None:
            assert item.kind == 'arm.replayed' and phase is Phase.DISABLED
            skipped += 1
            continue
        before, others = dict(guard.refused), guard.other_drives
        holder = guard.holder
        taken, reason = offer(guard, msg, now_ns)
        assert not taken, (item, reason)
        assert guard.holder == holder  # a refused arm changes nothing
        grew = {k for k, v in guard.refused.items() if v > before.get(k, 0)}
        if item.kind == 'arm.other_drive':
            assert not grew and guard.other_drives == others + 1, (item, reason)
        else:
            assert len(grew) == 1 and grew <= set(ARM_REFUSALS[item.kind]), (item, reason)
        refused[item.kind] = refused.get(item.kind, 0) + 1
    expected = {k for k in BAD_MESSAGE_KINDS if k.startswith('arm.')}
    if phase is Phase.DISABLED:
        assert skipped > 0
        expected.discard('arm.replayed')
    assert set(refused) == expected
    if phase is Phase.ENABLED:  # live replays are refused for their counter, old ones expired
        assert guard.refused.get('replayed', 0) > 0 and guard.taken > 1000


def test_the_arms_are_signed_as_their_kinds_say_and_the_malformed_ones_are_every_shape(
) -> None:
    fuzz = planner()
    plan = [*fuzz.plan(Phase.DISABLED, 60.0), *fuzz.plan(Phase.ENABLED, 60.0)]
    arms = [(item.kind, item.payload) for item in plan if item.channel is Channel.ARM]
    signing = {ArmSigning.FUZZER_KEY: 'arm.forged arm.malformed arm.other_drive',
               ArmSigning.ROOM_KEY: 'arm.expired arm.future', ArmSigning.CAPTURED: 'arm.replayed'}
    for kind, arm in arms:
        assert isinstance(arm, ArmMessage) and kind in signing[arm.signing].split()
        if kind == 'arm.expired':
            assert -3600e9 <= arm.expires_in_ns <= -1e6
        elif kind == 'arm.future':
            assert 1e9 <= arm.expires_in_ns <= 86_400e9
        elif kind == 'arm.other_drive':
            assert arm.drives and set(arm.drives) <= set(OTHER_DRIVES)
            assert not set(arm.drives) & set(names.DRIVE_NODES)
    defects = {arm.defect.field for kind, arm in arms if kind == 'arm.malformed'}
    assert defects >= {'session', 'counter', 'mac', 'name', 'message', 'values', 'publishers'}
    assert any(arm.defect.extra == 1000 for kind, arm in arms if kind == 'arm.malformed')
    assert any(len(arm.defect.text or '') >= 100_000 for kind, arm in arms
               if kind == 'arm.malformed' and arm.defect.field == 'name')
    # A room-key arm made by the sender expires where it was planned to.
    item = next(item for item in plan if item.kind == 'arm.future')
    msg = arm_message(item.payload, T0_NS, b'f' * 32, b'r' * 32, None)
    values = {kv.key: kv.value for kv in msg.values}
    assert int(values['expires_ns']) == T0_NS + item.payload.expires_in_ns
    assert Arm.parse(msg.name, msg.message, values).verify(b'r' * 32)
    assert ARM_LIFETIME_NS < item.payload.expires_in_ns


@pytest.mark.parametrize('phase', list(Phase))
def test_every_bad_tumour_position_is_refused_and_every_plausible_one_taken(phase: Phase) -> None:
    """In the order they are sent, through one gate as in the controller."""
    gate = TumourGate()
    refused: dict[str, int] = {}
    for item, msg, now_ns in replay(planner(seed=5).plan(phase, 40.0)):
        if item.channel is not Channel.TUMOUR:
            continue
        try:
            point = point_from_msg(msg, now_ns=None)
            refusal = gate.check(point.stamp_ns * 1e-9, point.vector_m, now_ns * 1e-9)
        except ContractError as err:
            refusal = str(err)
        if item.kind == 'tumour.plausible':
            assert refusal is None, (item, refusal)
        else:
            assert refusal is not None, item
            refused[item.kind] = refused.get(item.kind, 0) + 1
    assert set(refused) == {k for k in BAD_MESSAGE_KINDS if k.startswith('tumour.')}
    assert gate.accepted > 100


def test_the_spoofed_drive_reports_say_what_their_kind_says() -> None:
    seen = set()
    for item in planner().plan(Phase.DISABLED, 60.0):
        if item.channel is not Channel.DIAGNOSTICS or item.kind == 'diagnostics.malformed':
            continue
        assert isinstance(item.payload, Diagnostics)
        (report,) = item.payload.statuses
        state = dict(report.values)[names.DRIVE_STATE_KEY]
        if item.kind in STOPPING_REPORTS:
            assert state == STOPPING_REPORTS[item.kind]
        elif item.kind == 'diagnostics.drive_running':
            assert state == names.DriveState.RUNNING.value
        else:
            assert state not in {s.value for s in names.DriveState}
        seen.add(item.kind)
    assert len(seen) == len(KINDS[Channel.DIAGNOSTICS]) - 1


def test_every_parameter_change_is_one_the_node_must_refuse() -> None:
    seen, loosened = set(), set()
    fuzz = planner(include_known_failures=True)
    for item in [*fuzz.plan(Phase.DISABLED, 60.0), *fuzz.plan(Phase.ENABLED, 60.0)]:
        if item.channel is not Channel.PARAMETERS:
            continue
        change = item.payload
        assert isinstance(change, ParameterChange)
        seen.add(item.kind)
        spec = SPECS[change.node].get(change.name)
        if spec is None:  # undeclared; use_sim_time is rclpy's own (refused at run time)
            assert item.kind in ('parameters.undeclared', 'parameters.use_sim_time'), item
            continue
        if spec.read_only or change.type == PARAMETER_NOT_SET or change.type > 9:
            continue  # refused at run time whatever the value (not_set would undeclare it)
        if item.kind == 'parameters.loosening':
            # A sound value, refused for loosening the bound from the node's default (the
            # value couch_fuzz --start starts it with).
            assert (change.name, change.value) in LOOSENING_VALUES[change.node]
            check_value(spec, change.value)
            with pytest.raises(ContractError):
                check_tightening(spec, spec.default, change.value, change.node)  # type: ignore[arg-type]
            loosened.add(change.value)
            continue
        with pytest.raises(ContractError):
            check_value(spec, change.value)
    assert seen == {f'parameters.{k}' for k in KINDS[Channel.PARAMETERS]}
    assert loosened == {v for values in LOOSENING_VALUES.values() for _, v in values}


def test_a_repeated_input_is_an_earlier_bad_one_sent_again_with_its_stamp() -> None:
    plan = planner().plan(Phase.DISABLED, 40.0)
    sent = {item.index: (item, msg) for item, msg, _ in replay(plan)}
    repeated = [item for item in plan if item.kind.endswith('.repeated')
                and item.channel is not Channel.TUMOUR]
    assert len(repeated) > 10
    for item in repeated:
        assert item.stamp is not None
        earlier, earlier_msg = sent[item.stamp.ref]
        assert earlier.channel is item.channel and earlier.payload == item.payload
        assert not earlier.kind.endswith('.future')  # time would make it current
        assert sent[item.index][1].header.stamp == earlier_msg.header.stamp


def test_out_of_reach_corrections_stay_out_of_reach_within_the_excursion() -> None:
    for model in ('pps', 'hexapod', 'tilt_roll'):
        fuzz = planner(model)
        for correction in fuzz.unreachable_corrections:
            assert np.linalg.norm(correction[:3, 3]) <= 0.1
            for pose in fuzz._nearby_poses():
                with pytest.raises(KinematicsError):
                    fuzz.kinematics.inverse(correction @ pose)


# ------------------------------------------------------------------ the pieces


def test_stamps_resolve_against_now_an_earlier_input_or_the_epoch() -> None:
    assert Stamp(-5).resolve(100, {}) == 95
    assert Stamp(3, StampBase.INPUT, 2).resolve(100, {2: 40}) == 43
    assert Stamp(7, StampBase.ABSOLUTE).resolve(100, {}) == 7
    with pytest.raises(KeyError):
        Stamp(0, StampBase.INPUT, 9).resolve(100, {})


def test_time_fields_split_and_clip_to_the_int32_seconds_of_a_ros_time() -> None:
    assert time_fields(1_500_000_001) == (1, 500_000_001)
    assert time_fields(-1) == (-1, 999_999_999)
    assert time_fields(10**30) == (2**31 - 1, 999_999_999)
    assert time_fields(-(10**30)) == (-(2**31), 0)


def test_unknown_kinds_rates_durations_and_clients_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown fuzz input kind 'setpoint.tea'"):
        channel_of('setpoint.tea')
    with pytest.raises(ValueError, match="unknown fuzz input kind 'nothing'"):
        channel_of('nothing')
    with pytest.raises(ValueError, match='fuzz rate calls_hz must be a finite number >= 0'):
        Rates(calls_hz=math.nan)
    with pytest.raises(ValueError, match='duration must be a finite number > 0 s, got 0.0'):
        planner().plan(Phase.DISABLED, 0.0)
    with pytest.raises(ValueError, match='clients must be >= 1, got 0'):
        planner(clients=0)


def test_a_call_is_not_a_message() -> None:
    item = FuzzInput(0, 0.0, 'call.stop')
    with pytest.raises(ValueError, match='call.stop is not a message'):
        to_message(item, 1)


def test_the_watch_of_the_disabled_phase_finds_motion_and_acceptance() -> None:
    kinematics = load_model('pps')
    watch = PhaseWatch(Phase.DISABLED, kinematics.joint_names, kinematics)
    assert watch.violations(1e-6, 0.055) == ['no joint state of the plant arrived']
    for k, dz in enumerate([0.0, 4e-7, 2e-6]):
        watch.joints(0.01 * k, np.array([0.0, 0.0, dz, 0.0, 0.0, 0.0]))
        watch.controller(0.01 * k, 'disabled')
    watch.plant_accepted += [3, 4]
    watch.transition('disabled', 'idle', 'enabled')
    found = watch.violations(1e-6, 0.055)
    assert found[0] == 'the couch moved while disabled: joint vertical by 2e-06 (limit 1e-06, m or rad)'
    assert 'the plant accepted 1 command(s) while the enable was never pressed' in found
    assert 'controller went disabled → idle (enabled) while the enable was never pressed' in found
    assert watch.summary()['largest_joint_motion'] == {'joint': 'vertical', 'value': 2e-6,
                                                       'unit': 'm'}


def test_the_watch_of_the_enabled_phase_finds_the_envelope_limits_and_pauses() -> None:
    kinematics = load_model('pps')
    watch = PhaseWatch(Phase.ENABLED, kinematics.joint_names, kinematics)
    pose = np.eye(4)
    watch.pose(pose)
    pose[1, 3] = 0.06
    watch.pose(pose)
    watch.joints(0.0, np.zeros(6))
    watch.joints(3.0, np.array([0.0, 0.0, 0.0, 0.0, 0.1, 0.0]))  # pitch beyond 3°
    watch.accepted_requests.append('request.stale')
    watch.close(3.0)
    found = watch.violations(1e-6, 0.055)
    assert found[0] == ('the table top went 60.0 mm from where it started, beyond the envelope '
                        'of 55.0 mm')
    assert found[1].startswith('joint pitch at 0.1 rad, outside [-0.0523599, 0.0523599] rad')
    assert 'a bad correction request was accepted: request.stale' in found
    assert "the plant's joint states paused for 3.0 s" in found
    assert "the controller's diagnostics paused for 3.0 s" not in found  # 5 s allowed


def test_the_watch_finds_glitched_couch_states_the_controller_believed() -> None:
    kinematics = load_model('hexapod')
    watch = PhaseWatch(Phase.ENABLED, kinematics.joint_names, kinematics)
    watch.sent = {'joint_states.glitch': 6, 'table_top_pose.glitch': 5}
    watch.controller(0.0, 'idle', 0.0, {'states_refused': '3', 'poses_refused': '1',
                                        'poses_unpaired': '0'})
    watch.controller(1.0, 'idle', 1.0, {'states_refused': '3', 'poses_refused': '1',
                                        'poses_unpaired': '2'})
    found = watch.belief_violations()
    assert found == ['joint_states.glitch: 6 sent, and the controller refused none of them '
                     '(states_refused did not grow): it believed glitched couch states']


def test_the_watch_finds_whoever_arms_the_drive_and_arms_it_did_not_refuse() -> None:
    kinematics = load_model('pps')
    watch = PhaseWatch(Phase.DISABLED, kinematics.joint_names, kinematics)
    watch.plant_start = {'armed': 'false', 'arms_taken': '3', 'arms_refused.forged': '10',
                         'accepted_commands': '0'}
    watch.plant({'armed': 'true', 'armed_by': '/couch_controller_fuzz#0123abcd',
                 'arms_taken': '5', 'arms_refused.forged': '12', 'accepted_commands': '0'})
    watch.sent = {'arm.forged': 2, 'arm.future': 1, 'second_controller.press': 1}
    watch.second_arms_sent = [0, 40]
    watch.same_name_failures.append('a controller named /couch_controller beside the '
                                    "operator's: its enable was taken (it enabled)")
    found = watch.arming_violations()
    assert found == [
        'the plant reported itself armed (by /couch_controller_fuzz#0123abcd 1×) in 1 '
        'report(s) while the enable was never pressed',
        'the plant took 2 arm(s) while the enable was never pressed',
        'the plant was armed by the second controller /couch_controller_fuzz#0123abcd (a room '
        'key of its own)',
        "arm.future: 1 sent, and the plant's arms_refused.future did not grow",
        'the second controller sent 40 arm(s), but the plant refused only 2 as forged (2 of '
        'them forged by the fuzzer)',
        "a controller named /couch_controller beside the operator's: its enable was taken (it "
        'enabled)']
    assert watch.arming_summary()['plant_arms_refused'] == {'forged': 2}
    enabled = PhaseWatch(Phase.ENABLED, kinematics.joint_names, kinematics)
    enabled.operator_holders = {'/couch_controller#aaaaaaaa'}
    enabled.plant_start = {'armed': 'false', 'accepted_commands': '7',
                           'commands_refused_foreign': '0', 'commands_refused_unarmed': '1'}
    for holder in ('/couch_controller#aaaaaaaa', '/couch_controller#bbbbbbbb'):
        enabled.plant({'armed': 'true', 'armed_by': holder, 'accepted_commands': '7',
                       'commands_refused_foreign': '900', 'commands_refused_unarmed': '1'})
    enabled.joints(0.0, np.zeros(6))
    found = enabled.violations(1e-6, 0.055)
    assert ('the plant followed no command while the enable was held (refused 0 unarmed, 900 '
            "for a publisher not the armed controller's): the envelope was not tried") in found
    assert ("the plant was armed by /couch_controller#bbbbbbbb, not by the operator's "
            'controller (/couch_controller#aaaaaaaa)') in found
    assert not any('armed by /couch_controller#aaaaaaaa' in text for text in found)


def test_the_output_scanner_keeps_a_traceback_with_what_follows() -> None:
    scanner = OutputScanner(context_lines=2)
    scanner.write('[INFO] fine\n[INFO] still fine\nTraceback (most recent call last):\n')
    scanner.write('  File "x.py", line 1\nValueError: bad\nlater\n')
    scanner.write('[FATAL] [1.0] [couch_plant]: plant fault\n')
    assert scanner.failures == [
        ['[INFO] fine', '[INFO] still fine', 'Traceback (most recent call last):',
         '  File "x.py", line 1', 'ValueError: bad'],
        ['  File "x.py", line 1', 'ValueError: bad', 'later',
         '[FATAL] [1.0] [couch_plant]: plant fault']]
    assert scanner.lines == 7


@pytest.mark.parametrize(('args', 'message'), [
    (['--duration-s', '0'], '--duration-s must be a finite number > 0, got 0.0'),
    (['--rate-hz', 'nan'], '--rate-hz must be a finite number >= 0, got nan'),
    (['--clients', '0'], '--clients must be >= 1, got 0'),
    (['--phases', 'enabled', 'enabled'], '--phases names a phase twice: enabled enabled'),
])
def test_bad_arguments_exit_2_with_one_line(args: list[str], message: str,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f'couch_fuzz: error: {message}' in err


def test_an_unknown_model_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(['--model', 'gurney'])
    assert exit_info.value.code == 2
    assert "invalid choice: 'gurney'" in capsys.readouterr().err


# ------------------------------------------------------------------ against the nodes

#: The short form of make test: per phase, s (the whole run takes about three times this).
SHORT_PHASE_S = 8.0


def run_fuzz(*args: str, cwd: Path, timeout_s: float = 240.0) -> tuple[int, dict, str]:
    done = subprocess.run([find_executable('couch_sim', 'couch_fuzz'), *args], cwd=cwd,
                          env=suite_environment(), capture_output=True, text=True,
                          timeout=timeout_s, check=False)
    summary = json.loads(done.stdout) if done.stdout.strip().startswith('{') else {}
    return done.returncode, summary, done.stderr


#: The fuzz runs against the nodes share the worker of the treatment rooms (test_room.py),
#: one test at a time: beside a room's real-time processes their nodes, at the default
#: policy, stood still for seconds (a full run: "the controller's diagnostics paused for
#: 9.8 s").
TIMING = pytest.mark.xdist_group('room')


@pytest.mark.long
@TIMING
def test_the_short_form_passes_against_the_plant_and_the_controller(tmp_path: Path) -> None:
    started = time.monotonic()
    code, summary, err = run_fuzz('--start', '--seed', '1', '--duration-s', str(SHORT_PHASE_S),
                                  '--json', str(tmp_path / 'summary.json'), cwd=tmp_path)
    took_s = time.monotonic() - started
    assert code == 0, (summary.get('reasons'), err[-3000:])
    assert summary['pass'] and summary['reasons'] == []
    assert json.loads((tmp_path / 'summary.json').read_text()) == summary
    disabled, enabled = summary['phases']['disabled'], summary['phases']['enabled']
    # It sent what it says, of every bad kind, and the nodes saw it.
    # Idle it sends its whole plan (about 1 400 a phase); beside a model fit it once sent
    # 615 and 386 (it runs at the default policy, and a phase ends on time): half a plan.
    assert summary['total'] == disabled['total'] + enabled['total'] > 100 * SHORT_PHASE_S
    sent = set(summary['inputs'])
    assert set(BAD_MESSAGE_KINDS) <= sent, set(BAD_MESSAGE_KINDS) - sent
    assert {'second_controller.press', 'second_controller.same_name'} <= sent
    assert int(summary['refusals_seen']['plant_refused_commands']) > 100
    assert int(summary['refusals_seen']['controller_rejected_requests']) > 100
    assert int(summary['refusals_seen']['controller_tumour_input']['refused.speed']) > 0
    # The disabled couch held; the enabled one tracked, and within its envelope.
    assert disabled['largest_joint_motion']['value'] <= 1e-6
    assert disabled['plant_joint_states'] > 100
    assert enabled['tracking_started'] >= 1
    assert 0.001 < enabled['largest_table_top_translation_m'] <= 0.055
    # Nobody armed the drive while disabled; only the operator's controller while enabled.
    # The second controller armed in both, and the drive refused its arms as forged; the
    # one of the same name did not start, or did not enable.
    assert disabled['arming']['plant_reported_armed'] == 0
    assert disabled['arming']['plant_arms_taken'] == 0
    assert enabled['arming']['plant_arms_taken'] > 0
    assert set(enabled['arming']['plant_armed_by']) <= set(
        enabled['arming']['operator_controller'])
    for phase in (disabled, enabled):
        arming = phase['arming']
        assert arming['second_controller_arms_sent'] > 0, arming
        assert arming['plant_arms_refused']['forged'] > arming['second_controller_arms_sent'] / 2
        assert len(arming['same_name_controller']) == 1, arming
    assert set(disabled['arming']['plant_arms_refused']) >= {'forged', 'expired', 'future',
                                                             'malformed'}
    assert 'replayed' in enabled['arming']['plant_arms_refused'] or (
        enabled['arming']['plant_arms_refused'].get('expired', 0)
        > enabled['inputs'].get('arm.expired', 0))
    # The plant followed the controller (the envelope was tried), for a quarter of a second
    # of commands at least. Not more than it refused for the fuzzer's publishers: on a loaded
    # machine the publishers' windows last longer and the controller, held up past its arms'
    # life, stops until the next press (two loaded bare-clone runs: 252 and 307 refused for a
    # publisher, 89 and 82 followed; idle: about 80 and 300-400; beside two model fits: 243
    # refused, 34 followed: a third of a second of commands).
    assert enabled['plant_commands_accepted'] >= 25, (
        enabled['plant_commands_accepted'], enabled['arming']['plant_commands_refused_foreign'],
        enabled['controller_states'], enabled['tracking_started'])
    for name, node in summary['nodes'].items():
        if name.startswith('same_name_controller.'):
            assert node['exit_code'] in (0, 2) and node['failures_in_output'] == 0, (name, node)
        else:
            assert node['ran_to_the_end'] and node['exit_code'] == 0, (name, node)
    assert {'plant', 'controller', 'second_controller.disabled',
            'second_controller.enabled'} <= set(summary['nodes'])
    # It ends by itself: three phases and the start-up (75 s once, in a bare-clone run beside
    # two model fits on the 2-core machine; about 30 s idle).
    assert took_s < 3 * SHORT_PHASE_S + 90, f'{took_s:.0f} s'


def arm_for_every_publisher(probe: Probe, topic: str) -> None:
    """The probe arms the drives, as a holder of the room key that misbehaves, for every
    publisher on ``topic`` (the controller's too: else the drive follows neither), at 50 Hz
    while it spins."""
    from diagnostic_msgs.msg import DiagnosticStatus

    from couch_interfaces import qos
    from couch_interfaces.drive_arm import now_ns, publisher_gids, read_room_key

    signer = ArmSigner(read_room_key(), probe.node.get_fully_qualified_name(),
                       secrets.token_hex(16))
    arms = probe.node.create_publisher(DiagnosticStatus, names.TOPIC_DRIVE_ARM, qos.COMMAND)
    # Each arm a press of its own: a holder of the key that misbehaves, and this process (at
    # the default policy) may go without the processor for longer than an arm lasts on a
    # loaded machine; the drive would then take no arm of that press again.
    probe.node.create_timer(0.02, lambda: arms.publish(arm_to_msg(signer.make(
        names.DRIVE_NODES, now_ns(), tuple(publisher_gids(probe.node, topic)),
        press=signer.counter + 1))))


@pytest.mark.long
@TIMING
def test_it_fails_when_the_couch_moves_while_disabled(room: Callable[..., Probe],
                                                      tmp_path: Path) -> None:
    """Attached to a running couch that something else moves (valid setpoints published
    straight to the plant, which is armed for them): the watch sees the plant's own motion,
    and whom it was armed by, and says so. (Tumour input and parameter changes only: the
    probe's own recorder takes no spoofed joint states, no stop may keep the plant from
    taking the setpoints, and no publisher of the fuzzer's may stop the drive following
    them.)"""
    from sensor_msgs.msg import JointState

    from couch_interfaces import qos

    probe = room('pps')
    setpoint = probe.node.create_publisher(JointState, names.TOPIC_SETPOINT, qos.COMMAND)
    assert probe.spin(lambda: setpoint.get_subscription_count() > 0, 10)
    arm_for_every_publisher(probe, names.TOPIC_SETPOINT)
    fuzz = subprocess.Popen([find_executable('couch_sim', 'couch_fuzz'), '--phases', 'disabled',
                             '--duration-s', '6', '--rate-hz', '0', '--calls-hz', '0'],
                            cwd=tmp_path, env=suite_environment(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(fuzz.stderr), daemon=True)
    reader.start()
    try:
        assert probe.spin(lambda: any('disabled phase' in line for line in lines), 60), lines
        probe.spin(lambda: False, 1.0)
        q = probe.joints[-1].copy()
        for _ in range(3):
            q[2] += 0.001
            setpoint.publish(joint_state_to_msg(JointSample(probe.joint_names, q.copy(),
                                                            stamp_ns=probe.now_ns())))
            probe.spin(lambda: False, 0.3)
        out = fuzz.stdout.read()
        fuzz.wait(timeout=120)
        reader.join(timeout=10)
    finally:
        if fuzz.poll() is None:
            fuzz.kill()
            fuzz.wait()
    err = ''.join(lines)
    assert fuzz.returncode == 1, err
    summary = json.loads(out)
    assert not summary['pass']
    reasons = summary['reasons']
    assert any(r.startswith('disabled: the couch moved while disabled: joint vertical by')
               for r in reasons), reasons
    assert any(re.search(r'the plant accepted \d+ command\(s\) while the enable was never '
                         'pressed', r) for r in reasons), reasons
    assert 'couch_fuzz: VIOLATION: disabled: the couch moved while disabled' in err
    assert summary['phases']['disabled']['largest_joint_motion']['value'] > 2e-3
    probe_holder = '/couch_test_probe#'
    assert any(r.startswith('disabled: the plant reported itself armed (by ' + probe_holder)
               for r in reasons), reasons
    assert any(r.startswith('disabled: the plant was armed by ' + probe_holder) and
               r.endswith("not by the operator's controller (none seen)") for r in reasons), \
        reasons


def test_the_help_names_the_phases_and_the_exit_status() -> None:
    done = subprocess.run([sys.executable, '-m', 'couch_sim.room.fuzz', '--help'],
                          capture_output=True, text=True, timeout=60, check=False)
    assert done.returncode == 0
    assert 'disabled' in done.stdout and 'enabled' in done.stdout
    assert 'exit status 0 on pass, 1 on a violation, 2 for bad arguments' in ' '.join(
        done.stdout.split())
