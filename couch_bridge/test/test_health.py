"""The bridge's level and message: link, device state and a refusal that ages out."""

from __future__ import annotations

import pytest

from couch_bridge.health import bridge_health
from couch_bridge.link import LinkState
from couch_bridge.messages import FAULT_HEARTBEAT, DeviceState
from couch_interfaces.conversions import Level

REASON = 'hexapod;couch-mock-1;couch_sim mock 1 on /tmp/tty'


@pytest.mark.parametrize(('device', 'level'), [
    (DeviceState.ENABLED, Level.OK),
    (DeviceState.DISABLED, Level.WARN),
    (DeviceState.STOPPED, Level.WARN),
    (DeviceState.ESTOPPED, Level.ERROR),
    (DeviceState.FAULT, Level.ERROR),
])
def test_a_connected_link_reports_the_device_state(device: DeviceState, level: Level) -> None:
    health = bridge_health(LinkState.CONNECTED, REASON, device)
    assert health.level is level
    assert health.message == f'link connected: {REASON}; device {device.name.lower()}'
    assert not health.refusal_shown


@pytest.mark.parametrize(('link', 'level'), [
    (LinkState.CONNECTED, Level.OK),
    (LinkState.DEGRADED, Level.WARN),
    (LinkState.CONNECTING, Level.WARN),
    (LinkState.LOST, Level.ERROR),
])
def test_the_link_sets_the_level_of_an_enabled_device(link: LinkState, level: Level) -> None:
    assert bridge_health(link, 'why', DeviceState.ENABLED).level is level


def test_a_lost_link_says_nothing_of_the_device() -> None:
    # The last status is old: an enabled device then is not evidence of anything now.
    health = bridge_health(LinkState.LOST, 'nothing valid for 0.6 s', DeviceState.ENABLED)
    assert health.level is Level.ERROR and 'device' not in health.message
    # Nor does connecting: a device state is only judged while the stream is current.
    assert 'device' not in bridge_health(LinkState.CONNECTING, 'handshake', DeviceState.FAULT).message


def test_a_degraded_link_and_a_faulted_device_is_an_error_with_the_faults() -> None:
    health = bridge_health(LinkState.DEGRADED, 'status stream late', DeviceState.FAULT,
                           FAULT_HEARTBEAT)
    assert health.level is Level.ERROR
    assert health.message.endswith('device fault (host heartbeat lost)')


def test_no_device_state_yet_is_the_link_alone() -> None:
    assert bridge_health(LinkState.CONNECTED, REASON).level is Level.OK


@pytest.mark.parametrize(('age_s', 'shown'), [(0.0, True), (4.99, True), (5.0, False),
                                              (60.0, False), (None, False), (-1.0, False)])
def test_a_refusal_warns_until_it_ages_out(age_s: float | None, shown: bool) -> None:
    refusal = 'setpoint refused: SETPOINT position[0] = 2148.0 m or rad is outside ...'
    health = bridge_health(LinkState.CONNECTED, REASON, DeviceState.ENABLED, 0, refusal, age_s, 5.0)
    assert health.refusal_shown is shown
    assert health.level is (Level.WARN if shown else Level.OK)
    assert (refusal in health.message) is shown
    if shown:
        assert health.message.endswith(f'({age_s:.1f} s ago)')


def test_a_refusal_never_lowers_an_error() -> None:
    health = bridge_health(LinkState.CONNECTED, REASON, DeviceState.ESTOPPED, 0,
                           'reset refused: e-stop 0.3 s ago', 0.1, 5.0)
    assert health.level is Level.ERROR
    assert 'device estopped' in health.message and 'reset refused' in health.message


STATUS_REFUSAL = ('status at 1.002700 s implausible: base_leg_4 moved 0.005700 m in 2.700 ms '
                  'of device time (2.111 m/s), beyond 1.5 × its limit of 0.02009 m/s')


@pytest.mark.parametrize(('age_s', 'shown'), [(0.0, True), (4.99, True), (5.0, False),
                                              (None, False)])
def test_a_refused_status_warns_until_it_ages_out(age_s: float | None, shown: bool) -> None:
    health = bridge_health(LinkState.CONNECTED, REASON, DeviceState.ENABLED,
                           status_refusal=STATUS_REFUSAL, status_refusal_age_s=age_s)
    assert health.refusal_shown is shown
    assert health.level is (Level.WARN if shown else Level.OK)
    assert (STATUS_REFUSAL in health.message) is shown


def test_a_run_of_refused_statuses_is_an_error_while_it_lasts() -> None:
    fault = f'device fault: 10 statuses in a row refused, the last: {STATUS_REFUSAL}'
    health = bridge_health(LinkState.CONNECTED, REASON, DeviceState.ENABLED,
                           status_refusal=STATUS_REFUSAL, status_refusal_age_s=60.0,
                           status_fault=fault)
    assert health.level is Level.ERROR and health.message.endswith(fault)
    # Once the fault is over, the refusal ages out as any.
    assert bridge_health(LinkState.CONNECTED, REASON, DeviceState.ENABLED,
                         status_refusal=STATUS_REFUSAL, status_refusal_age_s=60.0).level is Level.OK
