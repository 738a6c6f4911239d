"""couch_record's nice value, as it declares it."""

from __future__ import annotations

import pytest


@pytest.mark.parametrize('bad', [-21, 20, 1.5, 'high', 10**9])
def test_the_recorders_nice_value_is_checked(bad: object) -> None:
    from couch_interfaces.params import check_value
    from couch_sim.bags.record import PARAMETERS

    spec = next(s for s in PARAMETERS if s.name == 'nice')
    assert check_value(spec, -10) == -10
    with pytest.raises((TypeError, ValueError)):
        check_value(spec, bad)
