"""couch_replay's choice of topics: command topics only when named (no ROS running)."""

from __future__ import annotations

import pytest

from couch_interfaces import names
from couch_interfaces.errors import ContractError
from couch_sim.bags.replay import (
    PARAMETERS,
    check_something_to_play,
    commands_played,
    left_out,
)
from couch_sim.bags.storage import TopicSelection, select_topics

ROOM_BAG = (names.TOPIC_TUMOR_POSITION, names.TOPIC_SETPOINT, names.TOPIC_JOINT_STATES,
            names.TOPIC_CORRECTION_REQUEST)


def test_by_default_a_replay_leaves_out_every_command_topic_and_says_so() -> None:
    selection = select_topics(ROOM_BAG, (), names.COMMAND_TOPICS)
    assert selection.played == (names.TOPIC_TUMOR_POSITION, names.TOPIC_JOINT_STATES)
    assert commands_played(selection) == ()
    assert left_out(selection) == ('/couch/setpoint, /couch/correction_request (command topics: '
                                   'played only when named in topics)')
    assert check_something_to_play('room_bag', selection) is selection


def test_a_named_command_topic_is_played_and_the_rest_left_out_as_not_named() -> None:
    selection = select_topics(ROOM_BAG, [names.TOPIC_SETPOINT], names.COMMAND_TOPICS)
    assert selection.played == (names.TOPIC_SETPOINT,)
    assert commands_played(selection) == (names.TOPIC_SETPOINT,)
    assert left_out(selection) == ('/patient/tumor_position, /couch/joint_states, '
                                   '/couch/correction_request (not in topics)')


def test_left_out_names_one_command_topic_and_none() -> None:
    assert left_out(TopicSelection(('/a',), ('/b',), (names.TOPIC_DRIVE_ARM,))) == (
        '/couch/drive/arm (command topic: played only when named in topics); /b (not in topics)')
    assert left_out(TopicSelection(('/a',), (), ())) == 'none'


def test_a_bag_of_command_topics_alone_is_refused_with_the_way_to_play_it() -> None:
    selection = select_topics((names.TOPIC_SETPOINT, names.TOPIC_DRIVE_ARM), (),
                              names.COMMAND_TOPICS)
    with pytest.raises(ContractError, match=(
            r'^room_bag: nothing to play: the bag has only command topics \(/couch/setpoint, '
            r'/couch/drive/arm\), which are played only when named '
            r"\(-p topics:=\"\['/couch/setpoint', '/couch/drive/arm'\]\"\)$")):
        check_something_to_play('room_bag', selection)
    with pytest.raises(ContractError, match='^room_bag: no topic to play$'):
        check_something_to_play('room_bag', TopicSelection((), (), ()))


def test_the_topics_help_names_the_command_topics() -> None:
    spec = next(s for s in PARAMETERS if s.name == 'topics')
    for topic in names.COMMAND_TOPICS:
        assert topic in spec.description
