"""The arming protocol's pure core: the room key, signed arms and the drive's guard."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from couch_interfaces.arming import (
    ARM_LIFETIME_NS,
    Arm,
    ArmError,
    ArmGuard,
    ArmSigner,
    RoomKeyError,
    create_key,
    load_key,
    load_or_create_key,
)

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
GID = 'ab' * 16
T0 = 1_700_000_000_000_000_000  # a system time, ns
MS = 1_000_000


def signer(session: str = '0' * 16, key: bytes = KEY, name: str = '/couch_controller') -> ArmSigner:
    return ArmSigner(key, name, session)


def guard() -> ArmGuard:
    return ArmGuard(KEY, 'couch_plant')


# ------------------------------------------------------------------ the key


def test_a_key_is_created_once_with_mode_0600_and_read_back(tmp_path: Path) -> None:
    path = tmp_path / 'sub' / 'room_key'
    assert create_key(path) is True
    assert create_key(path) is False  # kept, not replaced
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    key = load_key(path)
    assert len(key) == 32 and load_or_create_key(path) == key
    assert [p.name for p in path.parent.iterdir()] == ['room_key']  # no temporary left


@pytest.mark.parametrize('mode', [0o644, 0o640, 0o604, 0o660])
def test_a_key_others_can_read_or_write_is_refused(tmp_path: Path, mode: int) -> None:
    path = tmp_path / 'room_key'
    create_key(path)
    os.chmod(path, mode)
    with pytest.raises(RoomKeyError, match=f'mode {mode:04o}: others can read'):
        load_key(path)


@pytest.mark.parametrize('text', ['', 'zz' * 32, 'ab' * 31, 'ab' * 33])
def test_a_malformed_or_missing_key_is_refused(tmp_path: Path, text: str) -> None:
    with pytest.raises(RoomKeyError, match='No such file'):
        load_key(tmp_path / 'none')
    path = tmp_path / 'room_key'
    path.write_text(text)
    os.chmod(path, 0o600)
    with pytest.raises(RoomKeyError, match='64 hex digits'):
        load_key(path)


# ------------------------------------------------------------------ arms


def test_an_arm_round_trips_and_verifies_only_under_its_key() -> None:
    arm = signer().make(('couch_plant',), T0, (GID,))
    back = Arm.parse(','.join(arm.drives), arm.message, arm.values())
    assert back == arm and back.verify(KEY) and not back.verify(OTHER_KEY)
    assert back.expires_ns == T0 + ARM_LIFETIME_NS and back.counter == 1


@pytest.mark.parametrize('field, value', [
    ('drives', ('couch_bridge',)), ('controller', '/evil'), ('session', '1' * 16),
    ('counter', 99), ('expires_ns', T0 + 10 ** 12), ('publishers', ('cd' * 16,)),
    ('armed', False)])
def test_changing_any_field_breaks_the_code(field: str, value: object) -> None:
    arm = signer().make(('couch_plant',), T0, (GID,))
    fields = dict(arm.__dict__)
    fields[field] = value
    assert not Arm(**fields).verify(KEY)


@pytest.mark.parametrize('change, match', [
    ({'counter': '-1'}, 'counter'), ({'counter': '9' * 30}, 'counter'),
    ({'expires_ns': '1e9'}, 'expires_ns'), ({'expires_ns': str(2 ** 63)}, 'beyond'),
    ({'session': 'xyz'}, 'session'), ({'publishers': 'nothex'}, 'publishers'),
    ({'publishers': ','.join([GID] * 9)}, 'publishers'), ({'mac': 'ab'}, 'code'),
    ({'controller': 'a\0b'}, 'controller'), ({'controller': 'x' * 300}, 'controller')])
def test_a_malformed_arm_is_refused_with_the_field_named(change: dict[str, str],
                                                         match: str) -> None:
    values = signer().make(('couch_plant',), T0, (GID,)).values()
    values.update(change)
    with pytest.raises(ArmError, match=match):
        Arm.parse('couch_plant', 'arm', values)
    with pytest.raises(ArmError, match='without mac'):
        Arm.parse('couch_plant', 'arm', {k: v for k, v in values.items() if k != 'mac'})
    with pytest.raises(ArmError, match='neither'):
        Arm.parse('couch_plant', 'ARM', values)


# ------------------------------------------------------------------ the guard


def test_an_arm_holds_for_its_lifetime_and_then_lapses_once() -> None:
    g = guard()
    assert not g.armed(T0)
    taken, reason = g.offer(signer().make(('couch_plant',), T0, (GID,)), T0)
    assert taken, reason
    assert g.armed(T0 + ARM_LIFETIME_NS - 1) and not g.armed(T0 + ARM_LIFETIME_NS)
    assert not g.lapsed(T0 + 50 * MS)
    assert g.lapsed(T0 + ARM_LIFETIME_NS) and not g.lapsed(T0 + ARM_LIFETIME_NS + 1)


def test_an_arm_lasts_its_lifetime_from_its_arrival() -> None:
    """An arm whose expiry is a little ahead of the drive's clock (skew) still ends within
    the lifetime of its arrival; one delivered late (not yet expired) counts from its
    arrival too."""
    g = guard()
    assert g.offer(signer().make(('couch_plant',), T0 + 40 * MS, (GID,)), T0)[0]
    assert g.holder is not None and g.holder.until_ns == T0 + ARM_LIFETIME_NS
    late = signer('5' * 16)
    h = guard()
    assert h.offer(late.make(('couch_plant',), T0, (GID,)), T0 + 90 * MS)[0]
    assert h.holder is not None and h.holder.until_ns == T0 + 90 * MS + ARM_LIFETIME_NS


def test_a_disarm_ends_the_arm_at_once() -> None:
    g, s = guard(), signer()
    g.offer(s.make(('couch_plant',), T0, (GID,)), T0)
    taken, reason = g.offer(s.make(('couch_plant',), T0 + MS, (GID,), armed=False), T0 + MS)
    assert taken and 'disarmed' in reason
    assert not g.armed(T0 + MS) and g.lapsed(T0 + MS)


@pytest.mark.parametrize('arm, now, kind, match', [
    (signer(key=OTHER_KEY).make(('couch_plant',), T0, (GID,)), T0, 'forged', 'room key'),
    (signer().make(('couch_plant',), T0, (GID,)), T0 + ARM_LIFETIME_NS, 'expired', 'expired'),
    (signer().make(('couch_plant',), T0 - 3600 * 10 ** 9, (GID,)), T0, 'expired', 'expired'),
    (signer().make(('couch_plant',), T0 + 10 ** 9, (GID,)), T0, 'future', 'ahead')])
def test_forged_expired_and_future_arms_are_refused(arm: Arm, now: int, kind: str,
                                                    match: str) -> None:
    g = guard()
    taken, reason = g.offer(arm, now)
    assert not taken and match in reason
    assert g.refused == {kind: 1} and not g.armed(now) and g.last_refusal == reason


def test_an_arm_sent_again_is_refused_by_its_counter() -> None:
    g, s = guard(), signer()
    first = s.make(('couch_plant',), T0, (GID,))
    assert g.offer(first, T0)[0]
    taken, reason = g.offer(first, T0 + MS)
    assert not taken and 'counter 1 not above 1' in reason
    second = s.make(('couch_plant',), T0 + 2 * MS, (GID,))
    assert g.offer(second, T0 + 2 * MS)[0]
    assert not g.offer(first, T0 + 3 * MS)[0]  # an older one, later


def test_one_commander_at_a_time() -> None:
    g = guard()
    mine, theirs = signer('1' * 16), signer('2' * 16, name='/couch_controller')
    assert g.offer(mine.make(('couch_plant',), T0, (GID,)), T0)[0]
    taken, reason = g.offer(theirs.make(('couch_plant',), T0 + MS, ('cd' * 16,)), T0 + MS)
    assert not taken and 'armed by /couch_controller#11111111' in reason
    assert g.holder is not None and g.holder.session == '1' * 16
    # Once the holder's arm lapsed, another may take the drive.
    later = T0 + ARM_LIFETIME_NS + MS
    assert g.offer(theirs.make(('couch_plant',), later, ('cd' * 16,)), later)[0]
    assert g.holder is not None and g.holder.session == '2' * 16


def test_one_arm_may_name_several_drives() -> None:
    arm = signer().make(('couch_bridge', 'couch_plant'), T0, (GID,))
    back = Arm.parse('couch_bridge,couch_plant', 'arm', arm.values())
    assert back.verify(KEY) and guard().offer(back, T0)[0]
    with pytest.raises(ArmError, match='drives'):
        Arm.parse(','.join(['d'] * 9), 'arm', arm.values())


def test_arms_for_another_drive_are_not_refusals() -> None:
    g = guard()
    taken, _ = g.offer(signer().make(('couch_bridge',), T0, (GID,)), T0)
    assert not taken and g.other_drives == 1 and g.refused == {} and not g.armed(T0)


def test_commands_follow_only_the_armed_controllers_publishers() -> None:
    g = guard()
    assert 'not armed' in (g.command_refusal(T0, {GID: '/couch_controller'}) or '')
    g.offer(signer().make(('couch_plant',), T0, (GID,)), T0)
    assert g.command_refusal(T0, {GID: '/couch_controller'}) is None
    assert g.command_refusal(T0, {}) is None
    why = g.command_refusal(T0, {GID: '/couch_controller', 'cd' * 16: '/couch_replay'})
    assert why is not None and '/couch_replay' in why and 'does not own' in why
    assert 'not armed' in (g.command_refusal(T0 + ARM_LIFETIME_NS, {GID: '/c'}) or '')


def test_a_refused_arm_changes_nothing() -> None:
    g, s = guard(), signer()
    g.offer(s.make(('couch_plant',), T0, (GID,)), T0)
    holder = g.holder
    g.offer(signer(key=OTHER_KEY).make(('couch_plant',), T0 + MS, ('cd' * 16,)), T0 + MS)
    g.offer(signer('3' * 16).make(('couch_plant',), T0 + MS, ('cd' * 16,), armed=False), T0 + MS)
    assert g.holder == holder and g.armed(T0 + MS)


def test_a_signer_refuses_a_lifetime_beyond_the_bound() -> None:
    with pytest.raises(ArmError, match='lifetime'):
        ArmSigner(KEY, '/c', '0' * 16, lifetime_ns=ARM_LIFETIME_NS + 1)


def test_an_arm_that_ended_is_not_renewed_by_the_same_press() -> None:
    """A controller that stalled past its arm's life (or lost its link) cannot carry on where
    it left off: the drive takes only an arm of a later press."""
    g, s = guard(), signer()
    assert g.offer(s.make(('couch_plant',), T0, (GID,), press=1), T0)[0]
    later = T0 + ARM_LIFETIME_NS + 50 * MS
    assert g.lapsed(later)
    taken, reason = g.offer(s.make(('couch_plant',), later, (GID,), press=1), later)
    assert not taken and 'pressed again' in reason and g.refused == {'lapsed': 1}
    assert g.offer(s.make(('couch_plant',), later + MS, (GID,), press=2), later + MS)[0]
    # After a disarm, too.
    g.offer(s.make(('couch_plant',), later + 2 * MS, (GID,), armed=False, press=2), later + 2 * MS)
    assert not g.offer(s.make(('couch_plant',), later + 3 * MS, (GID,), press=2), later + 3 * MS)[0]
    # A new session (a restarted controller) starts its own presses.
    other = signer('4' * 16)
    assert g.offer(other.make(('couch_plant',), later + 4 * MS, (GID,), press=1), later + 4 * MS)[0]


def test_the_guard_names_the_arm_that_ended() -> None:
    g, s = guard(), signer()
    assert g.ended == ''
    g.offer(s.make(('couch_plant',), T0, (GID,), press=3), T0)
    assert g.lapsed(T0 + ARM_LIFETIME_NS)
    assert g.ended == '/couch_controller#00000000 press 3'
