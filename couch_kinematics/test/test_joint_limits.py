"""check_joints, the check the ideal plant applies to setpoints: every joint of every model,
beyond either end of its limit, is refused with the joint, value, limit and unit named."""

from __future__ import annotations

import numpy as np
import pytest

from couch_kinematics.errors import JointLimitError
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
