"""Conversions between the suite's plain types and standard ROS 2 messages.

Imports message classes, never rclpy. Outgoing values are validated when the plain
value is built (``__post_init__``); incoming messages are validated when decoded
(``*_from_msg``), which also checks frame ids and stamps. Every failure raises a
specific ``couch_interfaces.errors.ContractError`` naming the offending value.

Stamps are integers in ns (as ``rclpy.time.Time.nanoseconds``), so round trips are exact.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped, PoseStamped, TransformStamped, Vector3Stamped
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import JointState

from couch_interfaces.checks import (
    DEFAULT_MAX_AGE_S,
    check_finite_vector,
    check_frame_id,
    check_joint_names,
    check_rigid_matrix,
    check_stamp,
    check_unit_quaternion,
)
from couch_interfaces.drive_resets import ResetCount
from couch_interfaces.errors import (
    ArrayLengthError,
    ContractError,
    DiagnosticLevelError,
    NonFiniteError,
)
from couch_interfaces.names import DRIVE_RESETS_KEY, FRAME_ROOM, FRAME_TABLE_TOP
from couch_interfaces.quoting import MAX_TEXT, quote
from couch_interfaces.statuses import Level as Level  # here too, where it always was

_NS_PER_S = 1_000_000_000


def time_from_ns(stamp_ns: int) -> Time:
    """Return a ``builtin_interfaces/Time`` for a stamp in ns (>= 0)."""
    if stamp_ns < 0:
        msg = f'stamp {stamp_ns} ns is negative; ROS time stamps are >= 0'
        raise ContractError(msg)
    sec, nanosec = divmod(int(stamp_ns), _NS_PER_S)
    return Time(sec=sec, nanosec=nanosec)


def ns_from_time(stamp: Time) -> int:
    """Return a ``builtin_interfaces/Time`` as ns."""
    return int(stamp.sec) * _NS_PER_S + int(stamp.nanosec)


# --------------------------------------------------------------------------- joints


@dataclass(frozen=True, eq=False)
class JointSample:
    """Named joint positions (m or rad), optional velocities and efforts, and a stamp.

    Attributes:
        names: joint names, unique.
        position: shape (n,), m for prismatic and rad for revolute joints.
        velocity: shape (n,) in m/s or rad/s, or None.
        effort: shape (n,) in N or N·m, or None.
        stamp_ns: time of the sample, ns.
    """

    names: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray | None = None
    effort: np.ndarray | None = None
    stamp_ns: int = 0

    def __post_init__(self) -> None:
        names = check_joint_names(self.names, list(dict.fromkeys(self.names)))
        n = len(names)
        object.__setattr__(self, 'names', names)
        object.__setattr__(self, 'position', _joint_array(self.position, names, 'position'))
        for attr in ('velocity', 'effort'):
            value = getattr(self, attr)
            if value is not None:
                object.__setattr__(self, attr, _joint_array(value, names, attr))
        if n == 0:
            msg = 'a joint sample needs at least one joint'
            raise ArrayLengthError(msg)

    def as_dict(self) -> dict[str, float]:
        """Return ``{name: position}``."""
        return dict(zip(self.names, self.position.tolist()))

    def reordered(self, names: Sequence[str]) -> JointSample:
        """Return the same sample with joints in the order of ``names`` (the same set)."""
        check_joint_names(self.names, names)
        index = [self.names.index(n) for n in names]
        return JointSample(
            names=tuple(names),
            position=self.position[index],
            velocity=None if self.velocity is None else self.velocity[index],
            effort=None if self.effort is None else self.effort[index],
            stamp_ns=self.stamp_ns,
        )


def _joint_array(values: npt.ArrayLike, names: tuple[str, ...], what: str) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.shape != (len(names),):
        msg = (
            f'JointState {what} has shape {array.shape} for {len(names)} joint names '
            f'{list(names)}; the lengths must match'
        )
        raise ArrayLengthError(msg)
    bad = np.flatnonzero(~np.isfinite(array))
    if bad.size:
        i = int(bad[0])
        msg = f'JointState {what} of joint {names[i]!r} is {float(array[i])!r}; a finite value is required'
        raise NonFiniteError(msg)
    array.setflags(write=False)
    return array


def joint_state_to_msg(sample: JointSample, frame_id: str = '') -> JointState:
    """Return a ``sensor_msgs/JointState`` for ``sample`` (empty velocity/effort if None)."""
    msg = JointState()
    msg.header.stamp = time_from_ns(sample.stamp_ns)
    msg.header.frame_id = frame_id
    msg.name = list(sample.names)
    msg.position = sample.position.tolist()
    msg.velocity = [] if sample.velocity is None else sample.velocity.tolist()
    msg.effort = [] if sample.effort is None else sample.effort.tolist()
    return msg


def joint_state_from_msg(
    msg: JointState,
    *,
    expected_names: Sequence[str],
    now_ns: int | None,
    max_age_s: float = DEFAULT_MAX_AGE_S,
) -> JointSample:
    """Decode and validate a JointState, reordered to ``expected_names``.

    Velocity and effort may be empty (absent) or have one entry per name.

    Raises:
        JointNameError: unknown, missing or duplicated names.
        ArrayLengthError: position/velocity/effort lengths that differ from the names.
        NonFiniteError: a NaN or infinite entry (the message names the joint).
        StampError: a zero stamp or, with ``now_ns``, a stale or future one.
    """
    names = check_joint_names(list(msg.name), expected_names, 'JointState names')
    stamp_ns = check_stamp(ns_from_time(msg.header.stamp), now_ns=now_ns, max_age_s=max_age_s)
    velocity = np.asarray(msg.velocity, dtype=np.float64)
    effort = np.asarray(msg.effort, dtype=np.float64)
    sample = JointSample(
        names=names,
        position=np.asarray(msg.position, dtype=np.float64),
        velocity=velocity if velocity.size else None,
        effort=effort if effort.size else None,
        stamp_ns=stamp_ns,
    )
    return sample.reordered(expected_names)


# ------------------------------------------------------------------ rigid transforms


@dataclass(frozen=True, eq=False)
class StampedTransform:
    """A rigid transform ``child_frame_id`` → ``frame_id``: p_frame = R·p_child + t.

    As a correction request it is the motion applied to the table top in ``iec_fixed``;
    as a pose it is the table top's pose in ``iec_fixed``.

    Attributes:
        translation_m: shape (3,), m.
        quaternion_xyzw: shape (4,), unit (renormalized if within tolerance).
        stamp_ns: ns.
        frame_id: parent frame.
        child_frame_id: child frame.
    """

    translation_m: np.ndarray
    quaternion_xyzw: np.ndarray = field(default_factory=lambda: np.array([0.0, 0, 0, 1]))
    stamp_ns: int = 0
    frame_id: str = FRAME_ROOM
    child_frame_id: str = FRAME_TABLE_TOP

    def __post_init__(self) -> None:
        t = check_finite_vector(self.translation_m, 3, 'translation', 'm')
        q = check_unit_quaternion(self.quaternion_xyzw)
        t.setflags(write=False)
        q.setflags(write=False)
        object.__setattr__(self, 'translation_m', t)
        object.__setattr__(self, 'quaternion_xyzw', q)

    @classmethod
    def from_matrix(
        cls,
        child2frame: npt.ArrayLike,
        stamp_ns: int = 0,
        frame_id: str = FRAME_ROOM,
        child_frame_id: str = FRAME_TABLE_TOP,
    ) -> StampedTransform:
        """Build from a 4x4 homogeneous matrix, refusing one that is not rigid."""
        m = check_rigid_matrix(child2frame)
        return cls(
            translation_m=m[:3, 3],
            quaternion_xyzw=Rotation.from_matrix(m[:3, :3]).as_quat(),
            stamp_ns=stamp_ns,
            frame_id=frame_id,
            child_frame_id=child_frame_id,
        )

    @property
    def rotation(self) -> Rotation:
        """The rotation as a scipy ``Rotation``."""
        return Rotation.from_quat(self.quaternion_xyzw)

    @property
    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous matrix child → frame."""
        m = np.eye(4)
        m[:3, :3] = self.rotation.as_matrix()
        m[:3, 3] = self.translation_m
        return m


# The message arguments are Any: the generated message classes carry no type information.
def _quaternion_of(orientation: Any) -> list[float]:
    return [orientation.x, orientation.y, orientation.z, orientation.w]


def _set_quaternion(orientation: Any, q: np.ndarray) -> None:
    orientation.x, orientation.y, orientation.z, orientation.w = (float(v) for v in q)


def transform_to_msg(transform: StampedTransform) -> TransformStamped:
    """Return a ``geometry_msgs/TransformStamped``."""
    msg = TransformStamped()
    msg.header.stamp = time_from_ns(transform.stamp_ns)
    msg.header.frame_id = transform.frame_id
    msg.child_frame_id = transform.child_frame_id
    t = msg.transform.translation
    t.x, t.y, t.z = (float(v) for v in transform.translation_m)
    _set_quaternion(msg.transform.rotation, transform.quaternion_xyzw)
    return msg


def transform_from_msg(
    msg: TransformStamped,
    *,
    now_ns: int | None,
    max_age_s: float = DEFAULT_MAX_AGE_S,
    frame_id: str = FRAME_ROOM,
    child_frame_id: str = FRAME_TABLE_TOP,
) -> StampedTransform:
    """Decode and validate a TransformStamped.

    Raises:
        FrameIdError: a frame id or child frame id other than the expected ones.
        NonFiniteError: a NaN or infinite component.
        QuaternionNormError: a quaternion that is not unit within tolerance.
        StampError: a zero stamp or, with ``now_ns``, a stale or future one.
    """
    check_frame_id(msg.header.frame_id, frame_id)
    check_frame_id(msg.child_frame_id, child_frame_id, 'child_frame_id')
    stamp_ns = check_stamp(ns_from_time(msg.header.stamp), now_ns=now_ns, max_age_s=max_age_s)
    t = msg.transform.translation
    return StampedTransform(
        translation_m=np.array([t.x, t.y, t.z]),
        quaternion_xyzw=np.array(_quaternion_of(msg.transform.rotation)),
        stamp_ns=stamp_ns,
        frame_id=frame_id,
        child_frame_id=child_frame_id,
    )


def pose_to_msg(pose: StampedTransform) -> PoseStamped:
    """Return a ``geometry_msgs/PoseStamped`` of ``pose.child_frame_id`` in ``pose.frame_id``."""
    msg = PoseStamped()
    msg.header.stamp = time_from_ns(pose.stamp_ns)
    msg.header.frame_id = pose.frame_id
    p = msg.pose.position
    p.x, p.y, p.z = (float(v) for v in pose.translation_m)
    _set_quaternion(msg.pose.orientation, pose.quaternion_xyzw)
    return msg


def pose_from_msg(
    msg: PoseStamped,
    *,
    now_ns: int | None,
    max_age_s: float = DEFAULT_MAX_AGE_S,
    frame_id: str = FRAME_ROOM,
    child_frame_id: str = FRAME_TABLE_TOP,
) -> StampedTransform:
    """Decode and validate a PoseStamped as the pose of ``child_frame_id``.

    Raises:
        FrameIdError, NonFiniteError, QuaternionNormError, StampError: as
        ``transform_from_msg``.
    """
    check_frame_id(msg.header.frame_id, frame_id)
    stamp_ns = check_stamp(ns_from_time(msg.header.stamp), now_ns=now_ns, max_age_s=max_age_s)
    p = msg.pose.position
    return StampedTransform(
        translation_m=np.array([p.x, p.y, p.z]),
        quaternion_xyzw=np.array(_quaternion_of(msg.pose.orientation)),
        stamp_ns=stamp_ns,
        frame_id=frame_id,
        child_frame_id=child_frame_id,
    )


# --------------------------------------------------------------------------- vectors


@dataclass(frozen=True, eq=False)
class StampedVector:
    """A point or a displacement in a frame.

    Attributes:
        vector_m: shape (3,), m.
        stamp_ns: ns.
        frame_id: the frame the components are given in.
    """

    vector_m: np.ndarray
    stamp_ns: int = 0
    frame_id: str = FRAME_ROOM

    def __post_init__(self) -> None:
        v = check_finite_vector(self.vector_m, 3, 'vector', 'm')
        v.setflags(write=False)
        object.__setattr__(self, 'vector_m', v)


def _stamped_xyz(msg: Any, xyz: Any, vector: StampedVector) -> Any:
    msg.header.stamp = time_from_ns(vector.stamp_ns)
    msg.header.frame_id = vector.frame_id
    xyz.x, xyz.y, xyz.z = (float(v) for v in vector.vector_m)
    return msg


def point_to_msg(point: StampedVector) -> PointStamped:
    """Return a ``geometry_msgs/PointStamped``."""
    msg = PointStamped()
    return _stamped_xyz(msg, msg.point, point)


def point_from_msg(
    msg: PointStamped,
    *,
    now_ns: int | None,
    max_age_s: float = DEFAULT_MAX_AGE_S,
    frame_id: str = FRAME_ROOM,
) -> StampedVector:
    """Decode and validate a PointStamped.

    Raises:
        FrameIdError, NonFiniteError, StampError.
    """
    return _vector_from(msg.header, msg.point, now_ns, max_age_s, frame_id)


def vector3_to_msg(vector: StampedVector) -> Vector3Stamped:
    """Return a ``geometry_msgs/Vector3Stamped``."""
    msg = Vector3Stamped()
    return _stamped_xyz(msg, msg.vector, vector)


def vector3_from_msg(
    msg: Vector3Stamped,
    *,
    now_ns: int | None,
    max_age_s: float = DEFAULT_MAX_AGE_S,
    frame_id: str = FRAME_ROOM,
) -> StampedVector:
    """Decode and validate a Vector3Stamped.

    Raises:
        FrameIdError, NonFiniteError, StampError.
    """
    return _vector_from(msg.header, msg.vector, now_ns, max_age_s, frame_id)


def _vector_from(
    header: Any, xyz: Any, now_ns: int | None, max_age_s: float, frame_id: str
) -> StampedVector:
    check_frame_id(header.frame_id, frame_id)
    stamp_ns = check_stamp(ns_from_time(header.stamp), now_ns=now_ns, max_age_s=max_age_s)
    return StampedVector(
        vector_m=np.array([xyz.x, xyz.y, xyz.z]),
        stamp_ns=stamp_ns,
        frame_id=frame_id,
    )


# ----------------------------------------------------------------------- diagnostics


Value = str | float | int | bool


@dataclass(frozen=True)
class Status:
    """A diagnostic status: level, name, message, hardware id and key/value pairs.

    Values are kept as strings, as on the wire; floats are written with ``repr`` so that
    they read back exactly with ``float``.
    """

    level: Level
    name: str
    message: str = ''
    hardware_id: str = ''
    values: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.name:
            msg = 'a diagnostic status needs a non-empty name'
            raise ContractError(msg)
        object.__setattr__(self, 'level', _level(self.level))
        # Plain strings, as on the wire: a name or key may be a StrEnum member.
        object.__setattr__(self, 'name', str(self.name))
        values = {}
        for key, value in self.values.items():
            if not key:
                msg = f'diagnostic {self.name!r}: empty key for value {value!r}'
                raise ContractError(msg)
            values[str(key)] = _value_text(value)
        object.__setattr__(self, 'values', values)

    def float_value(self, key: str) -> float:
        """Return ``values[key]`` as a float."""
        return float(self.values[key])


def _value_text(value: Value) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else str(value)
    return str(value)


def _level(value: object) -> Level:
    raw = value[0] if isinstance(value, (bytes, bytearray)) and len(value) == 1 else value
    try:
        return Level(raw)  # type: ignore[arg-type]  # any value: ValueError if not a level
    except ValueError as err:
        msg = f'diagnostic level {value!r}; expected one of {[int(x) for x in Level]}'
        raise DiagnosticLevelError(msg) from err


def status_to_msg(status: Status) -> DiagnosticStatus:
    """Return a ``diagnostic_msgs/DiagnosticStatus``."""
    msg = DiagnosticStatus()
    msg.level = bytes([int(status.level)])
    # Bounded (quoting.py): a status never carries a huge input back whole.
    msg.name = quote(status.name, MAX_TEXT)
    msg.message = quote(status.message, MAX_TEXT)
    msg.hardware_id = quote(status.hardware_id, MAX_TEXT)
    msg.values = [KeyValue(key=quote(k, MAX_TEXT), value=quote(v, MAX_TEXT))
                  for k, v in status.values.items()]
    return msg


def status_from_msg(msg: DiagnosticStatus) -> Status:
    """Decode and validate a DiagnosticStatus.

    Raises:
        DiagnosticLevelError: a level other than OK, WARN, ERROR, STALE.
        ContractError: an empty name or key, a repeated key, or a drive's reset count
            (:data:`~couch_interfaces.names.DRIVE_RESETS_KEY`) that is not ``<run>:<count>``.
    """
    keys = [kv.key for kv in msg.values]
    repeated = sorted({k for k in keys if keys.count(k) > 1})
    if repeated:
        text = f'diagnostic {msg.name!r}: repeated keys {repeated}'
        raise ContractError(text)
    for kv in msg.values:
        if kv.key == DRIVE_RESETS_KEY:
            ResetCount.parse(kv.value)
    return Status(
        level=_level(msg.level),
        name=msg.name,
        message=msg.message,
        hardware_id=msg.hardware_id,
        values={kv.key: kv.value for kv in msg.values},
    )
