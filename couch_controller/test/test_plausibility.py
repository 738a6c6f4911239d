"""Which couch states the controller believes (couch_controller.plausibility), without ROS."""

from __future__ import annotations

import math

import numpy as np
import pytest

from couch_controller.errors import SettingsError
from couch_controller.motion import JointMove
from couch_controller.plausibility import PlausibilitySettings, PoseCrossCheck, StateCheck
from couch_kinematics.models import load_model
from couch_kinematics.poses import pose_from_correction

KIN = load_model('hexapod')
NAMES = KIN.joint_names
T0_NS = 1_000_000_000_000


def check(**settings: float) -> StateCheck:
    return StateCheck(NAMES, KIN.joint_units, KIN.velocity_limits, KIN.acceleration_limits,
                      PlausibilitySettings(**settings))  # type: ignore[arg-type]


def ns(t_s: float) -> int:
    return T0_NS + round(t_s * 1e9)


def feed(c: StateCheck, q: np.ndarray, t0_s: float, t1_s: float, dt_s: float = 0.01) -> int:
    """States at rest at ``q`` from ``t0_s`` to ``t1_s``; returns how many were refused."""
    refused = 0
    for t in np.arange(t0_s, t1_s + 1e-9, dt_s):
        refused += not c.offer(q, ns(float(t))).accepted
    return refused


HOME = np.zeros(6)


@pytest.mark.parametrize('dt_s', [0.001, 0.004, 0.01, 0.05])
@pytest.mark.parametrize('model', ['hexapod', 'pps', 'tilt_roll'])
def test_a_move_at_the_limits_is_believed_at_every_rate(model: str, dt_s: float) -> None:
    kin = load_model(model)
    c = StateCheck(kin.joint_names, kin.joint_units, kin.velocity_limits,
                   kin.acceleration_limits)
    start = np.zeros(6)
    correction = pose_from_correction([0.004, -0.012, 0.006], np.radians([1.5, 0.4, -0.6]))
    goal = kin.inverse(correction @ kin.forward(start))
    move = JointMove(start, goal, kin.velocity_limits, kin.acceleration_limits, 0.0)
    for t in np.arange(0.0, move.duration_s + 0.5, dt_s):
        verdict = c.offer(move.position(float(t)), ns(float(t)))
        assert verdict.accepted, (t, verdict.reason)
    assert c.refused == 0 and c.confirmed


def test_an_estop_at_full_speed_and_a_long_silence_are_believed() -> None:
    """Braking harder than the limit is possible (the brakes), so is a long gap in which the
    couch went on at its speed."""
    c = check()
    v = KIN.velocity_limits
    for k in range(40):  # at full speed for 0.4 s, from the start (the estimate settles)
        assert c.offer(HOME + v * 0.01 * k, ns(0.01 * k)).accepted
    stopped = HOME + v * 0.01 * 39
    assert c.offer(stopped, ns(0.40)).accepted  # stopped at once: the e-stop's brakes
    assert feed(c, stopped, 0.41, 0.6) == 0
    # Full speed again after 1 s without a state: within what the couch can do in 1 s.
    c2 = check()
    for k in range(40):
        c2.offer(HOME + v * 0.01 * k * 0.5, ns(0.01 * k))
    assert c2.offer(HOME + v * (0.195 + 0.9), ns(1.39)).accepted


def test_a_one_frame_glitch_is_refused_and_the_couch_stays_believed() -> None:
    c = check()
    assert feed(c, HOME, 0.0, 0.2) == 0 and c.confirmed
    glitch = HOME.copy()
    glitch[2] += 0.001
    verdict = c.offer(glitch, ns(0.21))
    assert not verdict.accepted and verdict.fault is None
    assert verdict.reason is not None and verdict.reason.startswith(
        f'joint {NAMES[2]} moved 1.000 mm in 10.0 ms of stamps')
    assert not c.confirmed and 'implausible' in (c.unconfirmed_reason() or '')
    last = c.last
    assert last is not None and last[1] == pytest.approx(HOME)  # the couch is where it was
    assert c.offer(HOME, ns(0.22)).accepted
    assert not c.confirmed  # confirmed again only after consistent states over 0.1 s
    assert feed(c, HOME, 0.23, 0.31) == 0 and not c.confirmed  # 0.09 s
    assert feed(c, HOME, 0.32, 0.32) == 0 and c.confirmed


@pytest.mark.parametrize('size_m', [0.001, 0.01, 0.05])
@pytest.mark.parametrize('dt_s', [0.001, 0.01])
def test_a_glitch_that_lasts_is_an_encoder_fault_within_0_05_s(size_m: float, dt_s: float) -> None:
    c = check()
    feed(c, HOME, 0.0, 0.2, dt_s)
    glitch = HOME + size_m  # every joint
    fault_at = None
    for k in range(1, 200):
        verdict = c.offer(glitch, ns(0.2 + k * dt_s))
        assert not verdict.accepted, (k, verdict)
        if verdict.fault is not None:
            fault_at = k * dt_s
            break
    assert fault_at is not None and fault_at <= 0.05 + dt_s
    assert c.fault is not None and 'implausible couch states in a row' in c.fault
    assert c.faults == 1
    # The glitch ends: the true states are believed again, but not confirmed until a reset.
    assert c.offer(HOME, ns(0.2 + fault_at + dt_s)).accepted
    assert (c.unconfirmed_reason() or '').startswith('encoder fault: ')
    c.reseed()
    assert feed(c, HOME, 0.5, 0.6) == 0 and c.confirmed


def test_a_glitch_every_other_state_faults_by_its_rate() -> None:
    c = check()
    feed(c, HOME, 0.0, 0.2)
    glitch, verdicts = HOME + 0.01, []
    for k in range(1, 41):
        verdicts.append(c.offer(glitch if k % 2 else HOME, ns(0.2 + k * 0.01)))
    faults = [k for k, v in enumerate(verdicts) if v.fault is not None]
    assert faults and faults[0] == 8, faults  # the fifth glitch
    assert verdicts[8].fault is not None and 'within 1 s' in verdicts[8].fault


def test_a_slow_step_within_the_acceleration_reach_of_a_glitch_faults_before_it_is_believed() -> None:
    """A 1 mm step at rest is within what the couch could do in 0.135 s at 1.5 × its
    acceleration; the refusals before that are a fault."""
    c = check()
    feed(c, HOME, 0.0, 0.2)
    glitch = HOME.copy()
    glitch[0] += 0.001
    verdicts = [c.offer(glitch, ns(0.2 + 0.01 * k)) for k in range(1, 20)]
    first_believed = next((k for k, v in enumerate(verdicts) if v.accepted), None)
    first_fault = next(k for k, v in enumerate(verdicts) if v.fault is not None)
    assert first_believed is None or first_fault < first_believed


def test_a_glitched_seed_is_replaced_by_the_states_after_it() -> None:
    c = check()
    assert c.offer(HOME + 0.01, ns(0.0)).accepted  # the first state: nothing to compare with
    verdict = c.offer(HOME, ns(0.01))
    assert verdict.accepted and verdict.reason is not None and 'starting again' in verdict.reason
    assert feed(c, HOME, 0.02, 0.12) == 0 and c.confirmed
    last = c.last
    assert last is not None and last[1] == pytest.approx(HOME)


def test_an_out_of_order_or_non_finite_state_is_refused() -> None:
    c = check()
    feed(c, HOME, 0.0, 0.2)
    earlier = c.offer(HOME, ns(0.1))
    assert not earlier.accepted and 'before the last accepted' in (earlier.reason or '')
    nan = HOME.copy()
    nan[1] = math.nan
    assert not c.offer(nan, ns(0.3)).accepted


def test_the_settings_are_checked() -> None:
    with pytest.raises(SettingsError, match='margin must be at least 1'):
        PlausibilitySettings(margin=0.9)
    with pytest.raises(SettingsError, match='confirm_s must be a finite number > 0'):
        PlausibilitySettings(confirm_s=math.nan)
    with pytest.raises(SettingsError, match='fault_count must be an integer >= 1'):
        PlausibilitySettings(fault_count=0)


# ---------------------------------------------------------------- the table-top pose


def test_a_pose_that_agrees_with_its_joints_is_believed_and_one_that_does_not_faults() -> None:
    poses = PoseCrossCheck(KIN.forward)
    q = KIN.inverse(pose_from_correction([0.0, 0.01, 0.0], [0.0, 0.0, 0.0]))
    pose = KIN.forward(q)
    assert poses.pose(ns(0.0), pose) == []  # waits for its joint state
    (verdict,) = poses.joints(ns(0.0), q)
    assert verdict.accepted
    believed = poses.believed
    assert believed is not None and believed[1] == pytest.approx(pose)
    off = pose.copy()
    off[2, 3] += 0.002
    verdicts = []
    for k in range(1, 8):
        assert poses.joints(ns(0.01 * k), q) == []
        (verdict,) = poses.pose(ns(0.01 * k), off)
        verdicts.append(verdict)
    assert all(not v.accepted for v in verdicts)
    assert verdicts[-1].fault is not None
    first = verdicts[0]
    assert first.reason is not None
    assert first.reason.startswith('table-top pose 2.000 mm, 0.000° from the forward kinematics')
    assert poses.fault is not None and 'disagree with the joints' in poses.fault
    believed = poses.believed
    assert believed is not None and believed[0] == ns(0.0)  # the last one that agreed


def test_a_pose_whose_joint_state_never_came_is_counted_unpaired() -> None:
    poses = PoseCrossCheck(KIN.forward)
    poses.pose(ns(0.0), KIN.forward(HOME))
    assert poses.joints(ns(0.01), HOME) == []
    assert poses.unpaired == 1 and poses.believed is None


def test_spoofed_poses_beside_the_drive_s_own_are_refused_but_are_no_fault() -> None:
    """A burst of spoofed poses (a publisher on the drive's topic, stamped alike) beside the
    drive's own, which agree: each spoof is refused, and none counts towards a fault; a
    batch of spoofs and the drive's pose paired at once yields every verdict."""
    poses = PoseCrossCheck(KIN.forward)
    q = HOME
    good, far = KIN.forward(q), KIN.forward(q).copy()
    far[0, 3] += 0.02
    refused = 0
    for k in range(30):  # 0.3 s: the drive's pose every 10 ms, spoofs at 1 kHz around it
        stamp = ns(0.01 * k)
        for j in range(3):  # spoofs stamped like the joint state, before its own pose
            verdicts = poses.pose(stamp + j * 100_000, far)
            assert verdicts == []
        verdicts = poses.joints(stamp, q) + poses.pose(stamp, good)
        assert [v.accepted for v in verdicts] == [False, False, False, True], verdicts
        refused += 3
        for j in range(3):  # and after it
            (late,) = poses.pose(stamp + (j + 1) * 300_000, far)
            assert not late.accepted and late.fault is None
            refused += 1
    assert poses.fault is None and poses.refused == refused
    believed = poses.believed
    assert believed is not None and believed[1] == pytest.approx(good)
