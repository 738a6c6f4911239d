"""Input echoed back is bounded (couch_interfaces.quoting)."""

from __future__ import annotations

import pytest

from couch_bridge.errors import BridgeError
from couch_controller.errors import CorrectionRejected
from couch_interfaces.checks import check_frame_id
from couch_interfaces.conversions import Level, Status, status_to_msg
from couch_interfaces.errors import ContractError, FrameIdError
from couch_interfaces.quoting import MAX_QUOTE, MAX_TEXT, quote, quoted


def test_quote_cuts_and_says_how_much() -> None:
    assert quote('x' * MAX_QUOTE) == 'x' * MAX_QUOTE
    cut = quote('y' * 1_000_000)
    assert cut == 'y' * MAX_QUOTE + '… (999700 more characters)'
    assert quoted('z' * 1_000_000) == repr('z' * 100) + '… (999900 more characters)'
    assert quoted('room') == "'room'" and quoted(3.5) == '3.5'


def test_a_1_mb_frame_id_is_refused_with_100_characters_of_it() -> None:
    with pytest.raises(FrameIdError) as err:
        check_frame_id('f' * 1_000_000, 'iec_fixed')
    assert len(str(err.value)) < 200
    assert str(err.value).endswith("(999900 more characters); expected 'iec_fixed'")


@pytest.mark.parametrize('error', [ContractError, CorrectionRejected, BridgeError])
def test_every_deployable_package_s_errors_are_bounded(error: type[Exception]) -> None:
    message = str(error('bad: ' + 'q' * 10_000_000))
    assert len(message) < MAX_TEXT + 40 and message.endswith('(9998005 more characters)')


def test_a_status_carries_no_huge_text() -> None:
    msg = status_to_msg(Status(Level.ERROR, 'n' * 5000, 'm' * 5000, 'h' * 5000,
                               {'k' * 5000: 'v' * 5000}))
    texts = [msg.name, msg.message, msg.hardware_id, msg.values[0].key, msg.values[0].value]
    assert all(len(t) < MAX_TEXT + 40 for t in texts), [len(t) for t in texts]
