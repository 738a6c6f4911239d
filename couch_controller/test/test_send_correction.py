"""The correction client's held enable: which answers owe a false, which refusals end the
run (no ROS needed: the answers are fakes of the futures rclpy returns)."""

from __future__ import annotations

from dataclasses import dataclass

from couch_controller.send_correction import HeldEnable

LAPSED = ('the enable lapsed (not refreshed within 0.5 s: a lost link or a stopped client); '
          'release it and press it again')


@dataclass
class Answer:
    success: bool
    message: str


class Future:
    def __init__(self) -> None:
        self.answer: Answer | None = None
        self.ended = False

    def done(self) -> bool:
        return self.ended

    def result(self) -> Answer | None:
        return self.answer

    def answered(self, success: bool, message: str = '') -> None:
        self.answer, self.ended = Answer(success, message), True


def test_nothing_sent_owes_nothing() -> None:
    answers = HeldEnable()
    answers.collect()
    assert not answers.owes_release and answers.refused is None


def test_a_true_taken_then_a_refresh_refused_for_the_lapse_owes_the_false() -> None:
    """Its own hold lapsed (a stopped client, a cut link): the refusal ends the run, with the
    controller's reason, and the false ends the lapse."""
    answers = HeldEnable()
    press, refresh, later = Future(), Future(), Future()
    answers.sent(press, refresh=False)
    answers.sent(refresh, refresh=True)
    assert answers.owes_release  # not answered yet: it may be taken
    press.answered(True, 'enabled until 12.500 s (idle)')
    refresh.answered(False, LAPSED)
    answers.collect()
    assert answers.refused == LAPSED and answers.owes_release
    answers.sent(later, refresh=True)
    later.answered(False, 'the enable has been held since before the stop: release it and '
                          'press it again')
    answers.collect()
    assert answers.refused == LAPSED  # the first refusal is the one reported


def test_a_press_refused_for_a_lapse_from_before_the_run_owes_no_false() -> None:
    """The lapse is another hold's (a pendant whose link is cut): this run's false would end
    it, and that pendant's refreshes, when its link returns, would be a press."""
    answers = HeldEnable()
    press = Future()
    answers.sent(press, refresh=False)
    press.answered(False, LAPSED)
    answers.collect()
    assert not answers.owes_release and answers.refused is None


def test_a_press_refused_with_the_hold_going_on_owes_the_false() -> None:
    for message in ('no couch state arriving: cannot enable',
                    'e-stop latched: reset first, then release the enable and press it again'):
        answers = HeldEnable()
        press = Future()
        answers.sent(press, refresh=False)
        press.answered(False, message)
        answers.collect()
        assert answers.owes_release and answers.refused is None  # a press, not a refresh


def test_a_call_that_ended_without_an_answer_owes_the_false() -> None:
    answers = HeldEnable()
    press = Future()
    answers.sent(press, refresh=False)
    press.ended = True
    answers.collect()
    assert answers.owes_release and not answers.waiting
