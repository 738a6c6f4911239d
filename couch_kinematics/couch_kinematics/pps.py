"""The NPTC patient positioning system (Flanz et al.): a six-axis serial positioner.

The chain from the room to the treatment point is a product of 4x4 frame matrices
(Flanz's A_i, one per moving joint, and a fixed last one to the treatment point):

    table_top2room = A1(lateral)·A2(longitudinal)·A3(vertical)·A4(rotation)·A5(pitch)·A6(roll)·A7

    A1 = Trans(column_base + lateral·X)      the carriage on the lateral rails under the floor
    A2 = Trans(longitudinal·Y)
    A3 = Trans(vertical·Z)                   the column
    A4 = Trans(rotary_axis - column_base)·Rz(rotation)    the turntable (rotary axis)
    A5 = Trans(pitch_axis - rotary_axis)·Rx(pitch)
    A6 = Trans(roll_axis - pitch_axis)·Ry(roll)
    A7 = Trans(-roll_axis)                   to the treatment point (the isocentre at home)

with all points given in ``iec_fixed`` at the zero position, so that the chain is the
identity there. Rotation, pitch and roll are therefore the intrinsic Z, X', Y'' angles of
the table top's orientation, and the translations follow in closed form.

Flanz's axes (lateral, longitudinal, vertical, rotary, pitch, roll) map to X, Y, Z, about Z,
about X', about Y''. Strokes and angle ranges are his Table 1: lateral 225.6 cm, longitudinal
147.3 cm, vertical 56 cm, rotary ±90° for treatment (±180° for patient handling), pitch and
roll ±3°. The default geometry puts the rotary axis through the isocentre (so that a pure
isocentric rotation moves only the rotary axis) at the end of a 2.5 m horizontal arm from
the column base, the lever arm of his accuracy example. For a target that is not on the
rotary axis, isocentric rotation needs compound motions of the translation axes, as the
paper says (``couch_kinematics.poses.pose_bringing_target_to_isocentre``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from couch_kinematics.base import CouchKinematics, Limit
from couch_kinematics.geometry import array, limit_pair, load_geometry, motion_limits
from couch_kinematics.poses import rigid_entries, rot_x, rot_y, rot_z

JOINT_NAMES = ('lateral', 'longitudinal', 'vertical', 'rotation', 'pitch', 'roll')


class SerialPPS(CouchKinematics):
    """The six-axis serial positioner of Flanz et al.

    Args:
        geometry: a YAML file; None for the packaged ``pps.yaml``.
        overrides: values replacing those of the file.
        handling: use the patient-handling rotary range (±180°) instead of the treatment
            range (±90°).
    """

    model = 'pps'
    joint_names = JOINT_NAMES
    joint_units = ('m', 'm', 'm', 'rad', 'rad', 'rad')

    def __init__(
        self,
        geometry: str | Path | None = None,
        overrides: dict[str, Any] | None = None,
        *,
        handling: bool = False,
    ) -> None:
        data, origin = load_geometry(geometry, 'pps.yaml')
        data = {**data, **(overrides or {})}
        self.origin = origin
        self._remember(geometry, overrides, handling=handling)
        self.handling = handling
        self.column_base_m = array(data, 'column_base_m', (3,), origin)
        self.rotary_axis_m = array(data, 'rotary_axis_m', (3,), origin)
        self.pitch_axis_m = array(data, 'pitch_axis_m', (3,), origin)
        self.roll_axis_m = array(data, 'roll_axis_m', (3,), origin)
        deg = math.pi / 180.0
        rotary_key = 'rotation_handling_deg' if handling else 'rotation_treatment_deg'
        self.joint_limits = (
            Limit('lateral', *limit_pair(data, 'lateral_m', origin), 'm',
                  *motion_limits(data, 'lateral', origin)),
            Limit('longitudinal', *limit_pair(data, 'longitudinal_m', origin), 'm',
                  *motion_limits(data, 'longitudinal', origin)),
            Limit('vertical', *limit_pair(data, 'vertical_m', origin), 'm',
                  *motion_limits(data, 'vertical', origin)),
            Limit('rotation', *limit_pair(data, rotary_key, origin, deg), 'rad',
                  *motion_limits(data, 'rotation', origin)),
            Limit('pitch', *limit_pair(data, 'pitch_deg', origin, deg), 'rad',
                  *motion_limits(data, 'pitch', origin)),
            Limit('roll', *limit_pair(data, 'roll_deg', origin, deg), 'rad',
                  *motion_limits(data, 'roll', origin)),
        )

    def chain(self, joints: npt.ArrayLike) -> np.ndarray:
        """Flanz's A_1 … A_7 for joints of shape (m, 6) (or (6,)), as (m, 7, 4, 4)."""
        q = np.atleast_2d(np.asarray(joints, dtype=np.float64))
        frames = np.tile(np.eye(4), (len(q), 7, 1, 1))
        frames[:, 0, :3, 3] = self.column_base_m
        frames[:, 0, 0, 3] += q[:, 0]
        frames[:, 1, 1, 3] = q[:, 1]
        frames[:, 2, 2, 3] = q[:, 2]
        offsets = (self.rotary_axis_m - self.column_base_m, self.pitch_axis_m - self.rotary_axis_m,
                   self.roll_axis_m - self.pitch_axis_m)
        # A4, A5, A6 rotate about Z, X, Y: (row, column) of the cosines in the 3x3 block.
        for index, (i, j), offset in zip((3, 4, 5), ((0, 1), (1, 2), (2, 0)), offsets):
            c, s = np.cos(q[:, index]), np.sin(q[:, index])
            frames[:, index, i, i] = c
            frames[:, index, j, j] = c
            frames[:, index, i, j] = -s
            frames[:, index, j, i] = s
            frames[:, index, :3, 3] = offset
        frames[:, 6, :3, 3] = -self.roll_axis_m
        return frames

    def frames(self, joints: npt.ArrayLike) -> list[np.ndarray]:
        """Flanz's A_1 … A_7 for one joint vector (A_7 fixed), each 4x4."""
        return list(self.chain(self.check_joints(joints, limits=False))[0])

    def forward(self, joints: npt.ArrayLike) -> np.ndarray:
        """Table-top pose: the product A_1 … A_7."""
        pose = np.eye(4)
        for frame in self.frames(joints):
            pose = pose @ frame
        return pose

    def inverse(self, table_top2room: npt.ArrayLike) -> np.ndarray:
        """Joints for a table-top pose: angles from the orientation, then the translations."""
        a, b, c, tx, d, e, f, ty, g, h, i, tz = rigid_entries(table_top2room)
        # R = Rz(rotation) Rx(pitch) Ry(roll): R[2,1] = sin(pitch).
        pitch = math.asin(max(-1.0, min(1.0, h)))
        rotation = math.atan2(-b, e)
        roll = math.atan2(-g, i)
        for limit, value in zip(self.joint_limits[3:], (rotation, pitch, roll)):
            limit.check(value)
        # Position of the treatment point: t = q_xyz + rotary + Rz·(p - r + Rx·(l - p + Ry·(-l))).
        lever = rot_z(rotation) @ (
            self.pitch_axis_m - self.rotary_axis_m
            + rot_x(pitch) @ (self.roll_axis_m - self.pitch_axis_m + rot_y(roll) @ -self.roll_axis_m)
        )
        xyz = np.array([tx, ty, tz]) - self.rotary_axis_m - lever
        joints = np.array([*xyz, rotation, pitch, roll])
        for limit, value in zip(self.joint_limits[:3], xyz.tolist()):
            limit.check(value)
        return joints

    def geometry(self) -> dict[str, Any]:
        """The parameters in use (SI)."""
        return {
            'source': self.origin,
            'column_base_m': self.column_base_m.tolist(),
            'rotary_axis_m': self.rotary_axis_m.tolist(),
            'pitch_axis_m': self.pitch_axis_m.tolist(),
            'roll_axis_m': self.roll_axis_m.tolist(),
            'rotary_range': 'handling' if self.handling else 'treatment',
            'limits': {lim.name: lim.as_dict() for lim in self.joint_limits},
        }
