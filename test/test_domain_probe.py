"""The demo's check that nobody else is on a domain before it takes it."""

from __future__ import annotations

import os

import pytest

from couch_interfaces.node_support import domain_is_quiet, isolate_domain


def test_a_domain_with_a_node_on_it_is_not_quiet(ros_node: object, domain_id: int) -> None:
    assert not domain_is_quiet(domain_id, listen_s=5.0)


def test_isolate_domain_keeps_the_users_choice(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv('ROS_DOMAIN_ID', '42')
    said: list[str] = []
    assert isolate_domain(said.append) is None
    assert os.environ['ROS_DOMAIN_ID'] == '42'
    assert said == ['ROS domain id 42 (from ROS_DOMAIN_ID)']


def test_isolate_domain_claims_a_quiet_one(monkeypatch: pytest.MonkeyPatch,
                                           domain_id: int) -> None:
    monkeypatch.delenv('ROS_DOMAIN_ID')
    said: list[str] = []
    claim = isolate_domain(said.append)
    try:
        assert claim is not None and claim.domain_id != domain_id
        assert os.environ['ROS_DOMAIN_ID'] == str(claim.domain_id)
        assert said == [f'ROS domain id {claim.domain_id} (a free one; set ROS_DOMAIN_ID to choose)']
    finally:
        if claim is not None:
            claim.release()
