"""The status protocol's enums: the wire text of every member, and round trips."""

from __future__ import annotations

import enum

import pytest

from couch_interfaces import names
from couch_interfaces.conversions import Level as ConversionsLevel
from couch_interfaces.conversions import Status, status_from_msg, status_to_msg
from couch_interfaces.statuses import (
    ANSWERS,
    OUTCOMES,
    CorrectionResult,
    ImagingState,
    Level,
    MotionState,
    StatusKey,
    StatusName,
)

#: The wire text clients have matched on since before the enums: it must not change.
WIRE = {
    StatusName: {'couch_controller/correction', 'couch_controller/motion',
                 'couch_controller/tumour_input', 'couch_imaging'},
    StatusKey: {'result', 'reason', 'retry', 'request_stamp_ns', 'repeats_held_back', 'state',
                'from', 'to'},
    CorrectionResult: {'accepted', 'rejected', 'settled', 'not_settled', 'aborted'},
    MotionState: {'disabled', 'idle', 'moving', 'tracking', 'stopped', 'fault', 'estop'},
    ImagingState: {'waiting', 'correcting', 'verifying', 'verified', 'failed'},
}

MEMBERS = [member for kind in WIRE for member in kind]


@pytest.mark.parametrize('kind', list(WIRE))
def test_the_wire_text_of_every_member(kind: type[enum.StrEnum]) -> None:
    assert {member.value for member in kind} == WIRE[kind]


@pytest.mark.parametrize('member', MEMBERS, ids=str)
def test_a_member_is_its_wire_text_and_parses_back(member: enum.StrEnum) -> None:
    text = member.value
    assert member == text and str(member) == text and f'{member}' == text
    assert type(member)(text) is member


@pytest.mark.parametrize('member', MEMBERS, ids=str)
def test_a_member_round_trips_through_a_diagnostic_status(member: enum.StrEnum) -> None:
    status = Status(Level.OK, StatusName.CORRECTION, f'{member}', 'hexapod', {StatusKey.RESULT: member})
    msg = status_to_msg(status)
    # Plain strings on the wire, not enum members.
    assert type(msg.name) is str and type(msg.values[0].key) is str
    assert type(msg.values[0].value) is str and msg.values[0].value == member.value
    back = status_from_msg(msg)
    assert back == status
    assert type(member)(back.values['result']) is member


def test_unknown_wire_text_is_refused() -> None:
    with pytest.raises(ValueError, match="'setled' is not a valid CorrectionResult"):
        CorrectionResult('setled')


def test_answers_and_outcomes_split_the_results() -> None:
    assert set(ANSWERS) | set(OUTCOMES) == set(CorrectionResult)
    assert not set(ANSWERS) & set(OUTCOMES)
    assert [r for r in CorrectionResult if not r.final] == [CorrectionResult.ACCEPTED]


def test_the_old_names_are_the_members() -> None:
    assert names.STATUS_CORRECTION is StatusName.CORRECTION
    assert names.STATUS_MOTION is StatusName.MOTION
    assert names.STATUS_TUMOUR_INPUT is StatusName.TUMOUR_INPUT
    assert ConversionsLevel is Level
