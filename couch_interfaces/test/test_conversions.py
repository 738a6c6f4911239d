"""Round trips and every refusal of the message conversions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from couch_interfaces import conversions as cv
from couch_interfaces.checks import MAX_FUTURE_S, QUATERNION_NORM_TOLERANCE
from couch_interfaces.errors import (
    ArrayLengthError,
    ContractError,
    DiagnosticLevelError,
    FrameIdError,
    JointNameError,
    NonFiniteError,
    NonRigidError,
    QuaternionNormError,
    StampError,
)
from couch_interfaces.names import FRAME_ROOM, FRAME_TABLE_TOP, CouchModel, joint_names

NOW_NS = 1_700_000_000_123_456_789
HEXAPOD = joint_names(CouchModel.HEXAPOD)
finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False)
stamps = st.integers(min_value=1, max_value=2**62)


def _joint_msg(**overrides: object) -> object:
    sample = cv.JointSample(
        names=HEXAPOD,
        position=np.linspace(0.001, 0.006, 6),
        velocity=np.zeros(6),
        stamp_ns=NOW_NS,
    )
    msg = cv.joint_state_to_msg(sample)
    for key, value in overrides.items():
        setattr(msg, key, value)
    return msg


# ------------------------------------------------------------------------- stamps


@given(stamps)
def test_time_round_trip_is_exact(stamp_ns: int) -> None:
    assert cv.ns_from_time(cv.time_from_ns(stamp_ns)) == stamp_ns


def test_negative_stamp_is_refused() -> None:
    with pytest.raises(ContractError, match='-5 ns is negative'):
        cv.time_from_ns(-5)


# ------------------------------------------------------------------------- joints


@pytest.mark.parametrize('model', list(CouchModel))
@pytest.mark.parametrize('with_velocity', [False, True])
@pytest.mark.parametrize('with_effort', [False, True])
def test_joint_state_round_trip(model: CouchModel, with_velocity: bool, with_effort: bool) -> None:
    rng = np.random.default_rng(7)
    names = joint_names(model)
    sample = cv.JointSample(
        names=names,
        position=rng.normal(size=6),
        velocity=rng.normal(size=6) if with_velocity else None,
        effort=rng.normal(size=6) if with_effort else None,
        stamp_ns=NOW_NS,
    )
    back = cv.joint_state_from_msg(
        cv.joint_state_to_msg(sample), expected_names=names, now_ns=NOW_NS
    )
    assert back.names == names
    np.testing.assert_array_equal(back.position, sample.position)
    for attr in ('velocity', 'effort'):
        if getattr(sample, attr) is None:
            assert getattr(back, attr) is None
        else:
            np.testing.assert_array_equal(getattr(back, attr), getattr(sample, attr))
    assert back.stamp_ns == NOW_NS
    assert back.as_dict() == dict(zip(names, sample.position.tolist()))


@given(st.lists(finite, min_size=6, max_size=6), st.permutations(range(6)), stamps)
def test_joint_state_in_any_order_is_reordered(
    position: list[float], order: list[int], stamp_ns: int
) -> None:
    msg = _joint_msg()
    msg.name = [HEXAPOD[i] for i in order]
    msg.position = [position[i] for i in order]
    msg.velocity = []
    msg.header.stamp = cv.time_from_ns(stamp_ns)
    back = cv.joint_state_from_msg(msg, expected_names=HEXAPOD, now_ns=None)
    assert back.names == HEXAPOD
    assert back.position.tolist() == position


def test_unknown_joint_name_is_refused() -> None:
    msg = _joint_msg(name=[*HEXAPOD[:5], 'base_leg_7'])
    with pytest.raises(JointNameError, match=r"unknown \['base_leg_7'\]"):
        cv.joint_state_from_msg(msg, expected_names=HEXAPOD, now_ns=NOW_NS)


def test_missing_joint_name_is_refused() -> None:
    msg = _joint_msg(name=list(HEXAPOD[:5]), position=[0.0] * 5, velocity=[])
    with pytest.raises(JointNameError, match=r"missing \['base_leg_6'\]"):
        cv.joint_state_from_msg(msg, expected_names=HEXAPOD, now_ns=NOW_NS)


def test_duplicated_joint_name_is_refused() -> None:
    msg = _joint_msg(name=[*HEXAPOD[:5], 'base_leg_1'])
    with pytest.raises(JointNameError, match=r"duplicated \['base_leg_1'\]"):
        cv.joint_state_from_msg(msg, expected_names=HEXAPOD, now_ns=NOW_NS)


@pytest.mark.parametrize('field', ['position', 'velocity', 'effort'])
def test_mismatched_array_length_is_refused(field: str) -> None:
    msg = _joint_msg(**{field: [0.0] * 5})
    with pytest.raises(ArrayLengthError, match=rf'{field} has shape \(5,\) for 6 joint names'):
        cv.joint_state_from_msg(msg, expected_names=HEXAPOD, now_ns=NOW_NS)


@pytest.mark.parametrize('field', ['position', 'velocity', 'effort'])
@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
def test_non_finite_joint_value_is_refused(field: str, bad: float) -> None:
    values = [0.0] * 6
    values[3] = bad
    msg = _joint_msg(**{field: values})
    with pytest.raises(NonFiniteError, match=rf"{field} of joint 'base_leg_4' is {bad!r}"):
        cv.joint_state_from_msg(msg, expected_names=HEXAPOD, now_ns=NOW_NS)


def test_joint_sample_refuses_nan_before_publishing() -> None:
    with pytest.raises(NonFiniteError, match="joint 'base_leg_1' is nan"):
        cv.JointSample(names=HEXAPOD, position=[math.nan, 0, 0, 0, 0, 0])


def test_empty_joint_sample_is_refused() -> None:
    with pytest.raises(ArrayLengthError, match='at least one joint'):
        cv.JointSample(names=(), position=[])


def test_joint_sample_arrays_are_read_only() -> None:
    sample = cv.JointSample(names=HEXAPOD, position=np.zeros(6))
    with pytest.raises(ValueError, match='read-only'):
        sample.position[0] = 1.0


# ------------------------------------------------------------------------- stamps in messages


def test_zero_stamp_is_refused() -> None:
    msg = _joint_msg()
    msg.header.stamp = cv.time_from_ns(0)
    with pytest.raises(StampError, match='0 ns; a set'):
        cv.joint_state_from_msg(msg, expected_names=HEXAPOD, now_ns=None)


def test_stale_stamp_is_refused() -> None:
    with pytest.raises(StampError, match=r'0\.600000 s old; at most 0\.5 s'):
        cv.joint_state_from_msg(
            _joint_msg(), expected_names=HEXAPOD, now_ns=NOW_NS + 600_000_000, max_age_s=0.5
        )


def test_future_stamp_is_refused() -> None:
    lead_ns = int((MAX_FUTURE_S + 0.01) * 1e9)
    with pytest.raises(StampError, match='s in the future'):
        cv.joint_state_from_msg(_joint_msg(), expected_names=HEXAPOD, now_ns=NOW_NS - lead_ns)


def test_stamp_within_age_is_accepted() -> None:
    back = cv.joint_state_from_msg(
        _joint_msg(), expected_names=HEXAPOD, now_ns=NOW_NS + 400_000_000, max_age_s=0.5
    )
    assert back.stamp_ns == NOW_NS


# ------------------------------------------------------------------------- transforms


def _random_transform(seed: int) -> cv.StampedTransform:
    rng = np.random.default_rng(seed)
    return cv.StampedTransform(
        translation_m=rng.uniform(-0.1, 0.1, 3),
        quaternion_xyzw=Rotation.random(random_state=seed).as_quat(),
        stamp_ns=NOW_NS,
    )


@pytest.mark.parametrize('seed', range(20))
def test_transform_round_trip(seed: int) -> None:
    original = _random_transform(seed)
    back = cv.transform_from_msg(cv.transform_to_msg(original), now_ns=NOW_NS)
    np.testing.assert_array_equal(back.translation_m, original.translation_m)
    np.testing.assert_allclose(back.quaternion_xyzw, original.quaternion_xyzw, atol=1e-15)
    assert (back.frame_id, back.child_frame_id) == (FRAME_ROOM, FRAME_TABLE_TOP)
    assert back.stamp_ns == NOW_NS


@pytest.mark.parametrize('seed', range(20))
def test_pose_round_trip(seed: int) -> None:
    original = _random_transform(seed)
    back = cv.pose_from_msg(cv.pose_to_msg(original), now_ns=NOW_NS)
    np.testing.assert_array_equal(back.translation_m, original.translation_m)
    np.testing.assert_allclose(back.quaternion_xyzw, original.quaternion_xyzw, atol=1e-15)
    assert back.stamp_ns == NOW_NS


@pytest.mark.parametrize('seed', range(20))
def test_matrix_round_trip(seed: int) -> None:
    original = _random_transform(seed)
    back = cv.StampedTransform.from_matrix(original.matrix, stamp_ns=NOW_NS)
    np.testing.assert_allclose(back.matrix, original.matrix, atol=1e-15)
    point = np.array([0.1, -0.2, 0.3])
    expected = original.rotation.apply(point) + original.translation_m
    np.testing.assert_allclose((original.matrix @ [*point, 1.0])[:3], expected, atol=1e-15)


def test_wrong_frame_id_is_refused() -> None:
    msg = cv.transform_to_msg(_random_transform(0))
    msg.header.frame_id = 'map'
    with pytest.raises(FrameIdError, match="header.frame_id is 'map'; expected 'iec_fixed'"):
        cv.transform_from_msg(msg, now_ns=NOW_NS)


def test_wrong_child_frame_id_is_refused() -> None:
    msg = cv.transform_to_msg(_random_transform(0))
    msg.child_frame_id = 'base_link'
    with pytest.raises(FrameIdError, match="child_frame_id is 'base_link'; expected 'table_top'"):
        cv.transform_from_msg(msg, now_ns=NOW_NS)


def test_wrong_pose_frame_id_is_refused() -> None:
    msg = cv.pose_to_msg(_random_transform(0))
    msg.header.frame_id = 'table_top'
    with pytest.raises(FrameIdError, match="'table_top'; expected 'iec_fixed'"):
        cv.pose_from_msg(msg, now_ns=NOW_NS)


@pytest.mark.parametrize('norm', [0.0, 0.5, 1.0 + 2 * QUATERNION_NORM_TOLERANCE, 2.0])
def test_non_unit_quaternion_is_refused(norm: float) -> None:
    msg = cv.transform_to_msg(_random_transform(1))
    q = msg.transform.rotation
    q.x, q.y, q.z, q.w = (v * norm for v in (q.x, q.y, q.z, q.w))
    with pytest.raises(QuaternionNormError, match='has norm'):
        cv.transform_from_msg(msg, now_ns=NOW_NS)


def test_nearly_unit_quaternion_is_renormalized() -> None:
    msg = cv.pose_to_msg(_random_transform(2))
    q = msg.pose.orientation
    scale = 1.0 + QUATERNION_NORM_TOLERANCE / 2
    q.x, q.y, q.z, q.w = (v * scale for v in (q.x, q.y, q.z, q.w))
    back = cv.pose_from_msg(msg, now_ns=NOW_NS)
    assert np.linalg.norm(back.quaternion_xyzw) == pytest.approx(1.0, abs=1e-15)


@pytest.mark.parametrize('bad', [math.nan, math.inf])
def test_non_finite_translation_is_refused(bad: float) -> None:
    msg = cv.transform_to_msg(_random_transform(3))
    msg.transform.translation.y = bad
    with pytest.raises(NonFiniteError, match=rf'translation\[1\] is {bad!r} m'):
        cv.transform_from_msg(msg, now_ns=NOW_NS)


def test_non_finite_quaternion_is_refused() -> None:
    msg = cv.pose_to_msg(_random_transform(3))
    msg.pose.orientation.w = math.nan
    with pytest.raises(NonFiniteError, match=r'quaternion \(x, y, z, w\)\[3\] is nan'):
        cv.pose_from_msg(msg, now_ns=NOW_NS)


def test_stale_transform_is_refused() -> None:
    msg = cv.transform_to_msg(_random_transform(4))
    with pytest.raises(StampError, match='s old'):
        cv.transform_from_msg(msg, now_ns=NOW_NS + 10**10)


def test_zero_stamp_pose_is_refused() -> None:
    msg = cv.pose_to_msg(_random_transform(4))
    msg.header.stamp = cv.time_from_ns(0)
    with pytest.raises(StampError, match='non-zero'):
        cv.pose_from_msg(msg, now_ns=None)


@pytest.mark.parametrize(
    ('matrix', 'pattern'),
    [
        (np.diag([1.0, 1.0, 1.01, 1.0]), 'not a rotation'),  # scaled
        (np.diag([1.0, 1.0, -1.0, 1.0]), r'det R = -1\.0'),  # reflection
        (np.array([[1, 0.001, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), 'not a rotation'),
        (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0.1, 1.0]]), 'last row'),
    ],
)
def test_non_rigid_matrix_is_refused(matrix: np.ndarray, pattern: str) -> None:
    with pytest.raises(NonRigidError, match=pattern):
        cv.StampedTransform.from_matrix(matrix)


def test_wrong_matrix_shape_is_refused() -> None:
    with pytest.raises(ArrayLengthError, match=r'expected shape \(4, 4\), got \(3, 3\)'):
        cv.StampedTransform.from_matrix(np.eye(3))


def test_nan_matrix_is_refused() -> None:
    m = np.eye(4)
    m[0, 3] = math.nan
    with pytest.raises(NonFiniteError, match=r'entries\[3\] is nan'):
        cv.StampedTransform.from_matrix(m)


def test_wrong_translation_length_is_refused() -> None:
    with pytest.raises(ArrayLengthError, match=r'expected shape \(3,\), got \(2,\)'):
        cv.StampedTransform(translation_m=[0.0, 0.0])


# ------------------------------------------------------------------------- vectors


@given(st.lists(finite, min_size=3, max_size=3), stamps)
def test_point_round_trip(xyz: list[float], stamp_ns: int) -> None:
    point = cv.StampedVector(vector_m=xyz, stamp_ns=stamp_ns)
    back = cv.point_from_msg(cv.point_to_msg(point), now_ns=None)
    assert back.vector_m.tolist() == xyz
    assert back.stamp_ns == stamp_ns
    assert back.frame_id == FRAME_ROOM


@given(st.lists(finite, min_size=3, max_size=3), stamps)
def test_vector3_round_trip(xyz: list[float], stamp_ns: int) -> None:
    vector = cv.StampedVector(vector_m=xyz, stamp_ns=stamp_ns, frame_id=FRAME_TABLE_TOP)
    back = cv.vector3_from_msg(
        cv.vector3_to_msg(vector), now_ns=None, frame_id=FRAME_TABLE_TOP
    )
    assert back.vector_m.tolist() == xyz
    assert back.stamp_ns == stamp_ns


def test_point_refusals() -> None:
    msg = cv.point_to_msg(cv.StampedVector(vector_m=[0.0, 0.0, 0.0], stamp_ns=NOW_NS))
    msg.header.frame_id = 'camera'
    with pytest.raises(FrameIdError, match="'camera'"):
        cv.point_from_msg(msg, now_ns=NOW_NS)
    msg.header.frame_id = FRAME_ROOM
    msg.point.z = math.nan
    with pytest.raises(NonFiniteError, match=r'vector\[2\] is nan m'):
        cv.point_from_msg(msg, now_ns=NOW_NS)
    msg.point.z = 0.0
    with pytest.raises(StampError, match='s old'):
        cv.point_from_msg(msg, now_ns=NOW_NS + 10**9)


def test_vector3_refusals() -> None:
    msg = cv.vector3_to_msg(cv.StampedVector(vector_m=[0.0, 0.0, 0.0], stamp_ns=NOW_NS))
    msg.vector.x = -math.inf
    with pytest.raises(NonFiniteError, match=r'vector\[0\] is -inf m'):
        cv.vector3_from_msg(msg, now_ns=NOW_NS)
    msg.vector.x = 0.0
    msg.header.stamp = cv.time_from_ns(0)
    with pytest.raises(StampError, match='non-zero'):
        cv.vector3_from_msg(msg, now_ns=NOW_NS)


# ------------------------------------------------------------------------- diagnostics


@pytest.mark.parametrize('level', list(cv.Level))
def test_status_round_trip(level: cv.Level) -> None:
    status = cv.Status(
        level=level,
        name='couch_plant: setpoints',
        message='ok',
        hardware_id='hexapod',
        values={'accepted': 3, 'rate_hz': 0.1 + 0.2, 'enabled': True, 'mode': 'hold'},
    )
    back = cv.status_from_msg(cv.status_to_msg(status))
    assert back == status
    assert back.level is level
    assert back.float_value('rate_hz') == 0.1 + 0.2
    assert back.values['enabled'] == 'true'


def test_unknown_level_is_refused() -> None:
    msg = cv.status_to_msg(cv.Status(level=cv.Level.OK, name='x'))
    msg.level = b'\x07'
    with pytest.raises(DiagnosticLevelError, match=r"level b'\\x07'"):
        cv.status_from_msg(msg)


def test_repeated_key_is_refused() -> None:
    msg = DiagnosticStatus(level=b'\x00', name='x')
    msg.values = [KeyValue(key='a', value='1'), KeyValue(key='a', value='2')]
    with pytest.raises(ContractError, match=r"repeated keys \['a'\]"):
        cv.status_from_msg(msg)


def test_a_drive_reset_count_that_is_not_one_is_refused() -> None:
    good = cv.Status(level=cv.Level.OK, name='couch_plant',
                     values={'drive_state': 'running', 'drive_resets': 'a1b2:3'})
    assert cv.status_from_msg(cv.status_to_msg(good)) == good
    for bad in ('', '3', 'a1b2:', 'a1b2:-3', 'a1b2:3.0'):
        msg = cv.status_to_msg(good)
        msg.values[1].value = bad
        with pytest.raises(ContractError, match='drive_resets'):
            cv.status_from_msg(msg)


def test_empty_status_name_is_refused() -> None:
    with pytest.raises(ContractError, match='non-empty name'):
        cv.status_from_msg(DiagnosticStatus(level=b'\x00', name=''))


def test_empty_key_is_refused() -> None:
    with pytest.raises(ContractError, match="empty key for value '1'"):
        cv.Status(level=cv.Level.OK, name='x', values={'': '1'})
