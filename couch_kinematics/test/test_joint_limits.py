"""Joint limits. check_joints, the check the ideal plant applies to setpoints: every joint of
every model, beyond either end of its limit, is refused with the joint, value, limit and unit
named. The joints' speed and acceleration limits, read from the geometry files."""

from __future__ import annotations

from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from couch_kinematics.errors import GeometryError, JointLimitError
from couch_kinematics.models import MODELS, load_model

CASES = [(model, index, side) for model in MODELS for index in range(6) for side in ('low', 'high')]


@pytest.mark.parametrize(('model', 'index', 'side'), CASES)
def test_check_joints_refuses_a_joint_beyond_its_limit(model: str, index: int, side: str) -> None:
    kinematics = load_model(model)
    limit = kinematics.joint_limits[index]
    joints = np.zeros(6)
    np.testing.assert_array_equal(kinematics.check_joints(joints), joints)  # home is inside
    span = limit.high - limit.low
    joints[index] = limit.low - 0.1 * span if side == 'low' else limit.high + 0.1 * span
    at = getattr(limit, side)
    with pytest.raises(JointLimitError,
                       match=rf'^{limit.name} = \S+ {limit.unit} is outside its limit {at:.9g} '
                             rf'{limit.unit}') as info:
        kinematics.check_joints(joints)
    assert (info.value.joint, info.value.value) == (limit.name, joints[index])
    # At the limit itself: accepted.
    joints[index] = at
    assert kinematics.check_joints(joints)[index] == at


#: The joints' motion limits of the packaged geometry files (m/s and m/s², or rad/s and
#: rad/s²): the hexapod's are the paper's (Jöhl et al. 2016), the others assumed.
PACKAGED_MOTION = {
    'hexapod': ([0.02009] * 6, [0.07293] * 6),
    'tilt_roll': ([0.03, 0.05, 0.02, 0.05, 0.005, 0.005], [0.06, 0.1, 0.04, 0.1, 0.01, 0.01]),
    'pps': ([0.05, 0.05, 0.03, 0.05, 0.01, 0.01], [0.1, 0.1, 0.06, 0.1, 0.02, 0.02]),
}


@pytest.mark.parametrize('model', sorted(PACKAGED_MOTION))
def test_every_joint_has_the_speed_and_acceleration_limits_of_its_geometry_file(model: str) -> None:
    kinematics = load_model(model)
    speed, accel = PACKAGED_MOTION[model]
    np.testing.assert_array_equal(kinematics.velocity_limits, speed)
    np.testing.assert_array_equal(kinematics.acceleration_limits, accel)
    described = kinematics.geometry()['limits']
    first = kinematics.joint_limits[0]
    assert described[first.name]['max_velocity'] == speed[0]
    assert described[first.name]['max_acceleration'] == accel[0]


def _geometry_without(model: str, tmp_path: Path, change: Callable[[dict[str, Any]], None]) -> Path:
    data = yaml.safe_load((resources.files('couch_kinematics') / 'geometry' / f'{model}.yaml').read_text())
    change(data)
    path = tmp_path / f'{model}.yaml'
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize('model', sorted(PACKAGED_MOTION))
def test_a_geometry_file_without_motion_limits_is_refused(model: str, tmp_path: Path) -> None:
    path = _geometry_without(model, tmp_path, lambda data: data.pop('joint_limits'))
    with pytest.raises(GeometryError, match=r'missing joint_limits\.\w+ \(max_velocity, max_acceleration\)'):
        load_model(model, path)


@pytest.mark.parametrize('bad', [0.0, -0.01, float('nan'), float('inf'), 'fast', None])
def test_a_motion_limit_that_is_not_finite_and_positive_is_refused(bad: object, tmp_path: Path) -> None:
    path = _geometry_without('hexapod', tmp_path,
                             lambda data: data['joint_limits']['base_leg'].update(max_velocity=bad))
    with pytest.raises(GeometryError, match=r'joint_limits\.base_leg\.max_velocity must be'):
        load_model('hexapod', path)
