"""The setpoint client's command line: parsing, units, refusals (no ROS needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from couch_controller.send_setpoint import (
    EXIT_INVALID,
    Resender,
    SetpointError,
    main,
    parse_assignment,
    requested_positions,
)
from couch_interfaces.names import CouchModel


def test_mm_and_degrees_become_si() -> None:
    wanted = requested_positions(CouchModel.PPS, ['vertical=0.01'], ['lateral=2.5'], ['rotation=90'])
    assert wanted == {'vertical': 0.01, 'lateral': 0.0025, 'rotation': math.pi / 2}


@pytest.mark.parametrize(
    ('text', 'pattern'),
    [('lateral', 'expected NAME=VALUE'), ('=3', 'expected NAME=VALUE'),
     ('lateral=abc', "'abc' is not a number"), ('lateral=nan', 'not a finite number'),
     ('lateral=inf', 'not a finite number')],
)
def test_malformed_assignment_is_refused(text: str, pattern: str) -> None:
    with pytest.raises(SetpointError, match=pattern):
        parse_assignment(text, 1.0)


def test_unknown_joint_is_refused() -> None:
    with pytest.raises(SetpointError, match="unknown joint 'base_leg_1' for the pps couch"):
        requested_positions(CouchModel.PPS, [], ['base_leg_1=1'], [])


def test_wrong_unit_is_refused() -> None:
    with pytest.raises(SetpointError, match="'rotation' is revolute: mm do not apply"):
        requested_positions(CouchModel.PPS, [], ['rotation=1'], [])
    with pytest.raises(SetpointError, match="'lateral' is prismatic: degrees do not apply"):
        requested_positions(CouchModel.PPS, [], [], ['lateral=1'])


def test_joint_given_twice_is_refused() -> None:
    with pytest.raises(SetpointError, match="'lateral' is given twice"):
        requested_positions(CouchModel.PPS, ['lateral=0.1'], ['lateral=1'], [])


def test_no_joint_is_refused() -> None:
    with pytest.raises(SetpointError, match='no joint given'):
        requested_positions(CouchModel.HEXAPOD, [], [], [])


def test_invalid_input_exits_2_without_starting_ros(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(['--model', 'hexapod', '--joint-deg', 'base_leg_1=3']) == EXIT_INVALID
    assert 'prismatic: degrees do not apply' in capsys.readouterr().err


def test_resend_is_due_only_while_no_joint_has_moved() -> None:
    tolerance = np.full(2, 1e-4)
    start = np.zeros(2)
    resender = Resender(start, tolerance, sent_s=10.0, period_s=1.0)
    assert not resender.due(10.9, start)
    assert resender.due(11.0, start + 0.5e-4)          # within tolerance: not an answer
    resender.sent(11.0)
    assert resender.resent == 1
    assert not resender.due(11.5, start)
    assert not resender.due(12.5, np.array([0.0, 2e-4]))  # one joint moved: answered
    assert resender.answered
    assert not resender.due(100.0, start)              # and it stays answered


def test_resending_can_be_turned_off() -> None:
    resender = Resender(np.zeros(1), np.full(1, 1e-4), sent_s=0.0, period_s=0.0)
    assert not resender.due(1e6, np.zeros(1))


@pytest.mark.parametrize('value', ['-1', 'nan', 'inf'])
def test_invalid_resend_period_exits_2(value: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(['--joint-mm', 'base_leg_1=1', '--resend-s', value]) == EXIT_INVALID
    assert '--resend-s' in capsys.readouterr().err


def test_a_halted_resender_never_sends_again_even_after_a_reset() -> None:
    resender = Resender(np.zeros(1), np.full(1, 1e-4), sent_s=0.0, period_s=1.0)
    assert resender.due(1.0, np.zeros(1))
    resender.halt("couch_plant reported drive state 'estop'")
    resender.halt('a later report')  # the first reason is kept
    assert resender.halted == "couch_plant reported drive state 'estop'"
    assert not resender.due(5.0, np.zeros(1))
    assert not resender.due(1e6, np.zeros(1))  # latched: nothing undoes it
