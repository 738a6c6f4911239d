"""The names table: models, joints, units, and the topic/QoS contract."""

from __future__ import annotations

import pytest
from rclpy.qos import DurabilityPolicy, QoSCompatibility, ReliabilityPolicy, qos_check_compatible

from couch_interfaces import contract, names, qos
from couch_interfaces.errors import UnknownModelError


@pytest.mark.parametrize('model', list(names.CouchModel))
def test_every_model_round_trips_through_its_name(model: names.CouchModel) -> None:
    assert names.CouchModel.parse(model.value) is model
    assert names.CouchModel.parse(model) is model


def test_unknown_model_is_refused() -> None:
    with pytest.raises(UnknownModelError, match="unknown couch model 'stewart'; expected one of"):
        names.CouchModel.parse('stewart')


def test_joint_names_of_each_model() -> None:
    assert names.joint_names('tilt_roll') == (
        'pedestal_x', 'pedestal_y', 'pedestal_z', 'turntable', 'actuator_1', 'actuator_2')
    assert names.joint_names('hexapod') == tuple(f'base_leg_{i}' for i in range(1, 7))
    assert names.joint_names('pps') == (
        'lateral', 'longitudinal', 'vertical', 'rotation', 'pitch', 'roll')


@pytest.mark.parametrize('kind', list(names.JointKind))
def test_joint_kind_units(kind: names.JointKind) -> None:
    assert kind.unit == {'prismatic': 'm', 'revolute': 'rad'}[kind.value]


def test_revolute_joints_are_the_rotations() -> None:
    revolute = {s.name for m in names.CouchModel for s in names.joint_specs(m)
                if s.kind is names.JointKind.REVOLUTE}
    assert revolute == {'turntable', 'rotation', 'pitch', 'roll'}


def test_every_topic_name_is_in_the_contract() -> None:
    topic_names = {v for k, v in vars(names).items() if k.startswith('TOPIC_')}
    assert topic_names == set(contract.TOPICS)
    service_names = {v for k, v in vars(names).items() if k.startswith('SERVICE_')}
    assert service_names == set(contract.SERVICES)


def test_commands_are_reliable_and_not_latched() -> None:
    for topic in (names.TOPIC_SETPOINT, names.TOPIC_CORRECTION_REQUEST, names.TOPIC_REFERENCE_POSE):
        profile = contract.TOPICS[topic].qos
        assert profile.reliability is ReliabilityPolicy.RELIABLE
        assert profile.durability is DurabilityPolicy.VOLATILE


def test_state_serves_reliable_and_best_effort_subscribers() -> None:
    for subscriber in (qos.STATE, qos.STATE_LATEST, qos.STATE_BEST_EFFORT):
        compatibility, _ = qos_check_compatible(qos.STATE, subscriber)
        assert compatibility == QoSCompatibility.OK
    # The reverse does not hold, which is why state is published reliable.
    compatibility, _ = qos_check_compatible(qos.STATE_BEST_EFFORT, qos.STATE)
    assert compatibility == QoSCompatibility.ERROR
    # A node that acts on the present state keeps only the newest samples, and is still
    # sent every one reliably (a bridge's or plant's publisher cannot tell it apart).
    assert qos.STATE_LATEST.depth == 2
    assert qos.STATE_LATEST.reliability is ReliabilityPolicy.RELIABLE


def test_status_is_latched_for_late_subscribers() -> None:
    profile = contract.TOPICS[names.TOPIC_CORRECTION_STATUS].qos
    assert profile.durability is DurabilityPolicy.TRANSIENT_LOCAL
    assert qos_check_compatible(profile, qos.LATCHED_STATUS)[0] == QoSCompatibility.OK
