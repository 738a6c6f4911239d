"""The demo moves every joint of each model, in the right unit."""

from __future__ import annotations

import pytest

from couch_controller.send_setpoint import requested_positions
from couch_interfaces.names import CouchModel, joint_names
from couch_sim.room.demo import demo_arguments


@pytest.mark.parametrize('model', list(CouchModel))
def test_demo_moves_every_joint(model: CouchModel) -> None:
    argv = demo_arguments(model)
    si = [v for k, v in zip(argv, argv[1:]) if k == '--joint']
    mm = [v for k, v in zip(argv, argv[1:]) if k == '--joint-mm']
    deg = [v for k, v in zip(argv, argv[1:]) if k == '--joint-deg']
    wanted = requested_positions(model, si, mm, deg)
    assert set(wanted) == set(joint_names(model))
    assert all(value != 0.0 for value in wanted.values())
