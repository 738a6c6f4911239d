"""Claims on ROS domain ids: held ids are skipped, refused ones released, exhaustion named."""

from __future__ import annotations

from pathlib import Path

import pytest

from couch_interfaces.domains import FIRST_DOMAIN_ID, LAST_DOMAIN_ID, claim_domain_id
from couch_interfaces.errors import ContractError


def test_a_held_id_is_skipped_and_a_released_one_reused(tmp_path: Path) -> None:
    first = claim_domain_id(start=7, lock_dir=tmp_path)
    second = claim_domain_id(start=7, lock_dir=tmp_path)
    assert (first.domain_id, second.domain_id) == (7, 8)
    first.release()
    first.release()  # idempotent
    assert claim_domain_id(start=7, lock_dir=tmp_path).domain_id == 7


def test_refused_candidates_are_released(tmp_path: Path) -> None:
    claim = claim_domain_id(accept=lambda d: d >= 12, start=10, lock_dir=tmp_path)
    assert claim.domain_id == 12
    # 10 and 11 were refused and given back: a plain claim gets them.
    assert claim_domain_id(start=10, lock_dir=tmp_path).domain_id == 10


def test_ids_wrap_around_and_stay_in_range(tmp_path: Path) -> None:
    assert claim_domain_id(start=LAST_DOMAIN_ID, lock_dir=tmp_path).domain_id == LAST_DOMAIN_ID
    assert claim_domain_id(start=LAST_DOMAIN_ID, lock_dir=tmp_path).domain_id == FIRST_DOMAIN_ID


def test_no_free_id_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ContractError, match=r'no free ROS domain id in 1-100.*ROS_DOMAIN_ID'):
        claim_domain_id(accept=lambda _d: False, lock_dir=tmp_path)
