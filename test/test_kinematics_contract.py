"""couch_kinematics mirrors couch_interfaces' joint names and units (it may not import them)."""

from __future__ import annotations

import pytest

from couch_interfaces.names import CouchModel, joint_specs
from couch_kinematics.models import MODELS, load_model


@pytest.mark.parametrize('model', list(CouchModel))
def test_joint_names_and_units_match_the_contract(model: CouchModel) -> None:
    kinematics = load_model(model.value)
    specs = joint_specs(model)
    assert kinematics.joint_names == tuple(s.name for s in specs)
    assert kinematics.joint_units == tuple(s.kind.unit for s in specs)
    assert tuple(lim.name for lim in kinematics.joint_limits) == kinematics.joint_names


def test_every_contract_model_has_kinematics() -> None:
    assert set(MODELS) == {m.value for m in CouchModel}
