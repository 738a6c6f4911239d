"""Which drive reports the controller follows around its own resets (pure logic)."""

from __future__ import annotations

import pytest

from couch_controller.drive_reports import FLOOR_S, HEAR_S, DriveReport, DriveReports
from couch_interfaces.drive_resets import ResetCount
from couch_interfaces.errors import ContractError

T = 100.0  # s, any clock


def report(state: str, count: int, run: str = 'run-a', drive: str = 'couch_plant') -> DriveReport:
    return DriveReport(drive, state, ResetCount(run, count))


def send_reset(f: DriveReports, now_s: float = T) -> None:
    """A reset queued and sent to the drive at once."""
    f.reset_queued(now_s)
    f.reset_dispatched()


def test_reset_count_round_trips_and_refuses_what_is_not_one() -> None:
    count = ResetCount.start()
    assert count.count == 0 and count.run
    assert ResetCount.start().run != count.run  # each run of a drive is its own
    assert ResetCount.parse(str(count.taken().taken())) == ResetCount(count.run, 2)
    assert ResetCount.parse('a:b:7') == ResetCount('a:b', 7)
    for bad in ('', '7', ':7', 'run:', 'run:-1', 'run:1.5', 'run: 3', 'run:٣',
                'run:' + '9' * 40):
        with pytest.raises(ContractError, match='drive_resets'):
            ResetCount.parse(bad)


def test_a_report_from_before_the_reset_is_dropped_whichever_comes_first() -> None:
    f = DriveReports()
    assert f.admit(report('estop', 3), T)  # the drive was e-stopped: followed
    send_reset(f)
    # The drive's e-stop report, published before it took the reset, comes during the reset
    # and after its answer: neither may stop the couch the operator released.
    assert not f.admit(report('estop', 3), T)
    assert f.reset_answered(taken=True, now_s=T) == []
    assert not f.admit(report('estop', 3), T)
    assert f.admit(report('running', 4), T)


def test_an_estop_after_the_reset_is_followed_at_once_even_before_the_answer() -> None:
    f = DriveReports()
    f.admit(report('running', 3), T)
    send_reset(f)
    # The drive took the reset (count 4), then its button was pressed: the report beats the
    # answer. It is news, followed now, not a second later.
    assert f.admit(report('estop', 4), T)
    assert f.reset_answered(taken=True, now_s=T) == []
    assert f.admit(report('estop', 4), T)


def test_a_refused_reset_gives_back_the_report_kept_meanwhile() -> None:
    f = DriveReports()
    f.admit(report('running', 3), T)
    send_reset(f)
    kept = report('estop', 3)  # e-stopped before the reset, which the drive then refused
    assert not f.admit(kept, T)
    assert f.reset_answered(taken=False, now_s=T) == [kept]
    assert f.admit(report('estop', 3), T)  # nothing was reset: the count still says now
    assert f.reset_answered(taken=True, now_s=T) == []  # an answer with no reset sent: nothing


def test_only_the_latest_kept_report_per_drive_comes_back() -> None:
    f = DriveReports()
    f.admit(report('running', 1), T)
    f.admit(report('running', 8, drive='couch_bridge'), T)
    send_reset(f)
    f.admit(report('stopped', 1), T)
    f.admit(report('estop', 1), T)
    f.admit(report('fault', 8, drive='couch_bridge'), T)
    back = f.reset_answered(taken=False, now_s=T)
    assert sorted((r.drive, r.state) for r in back) == [('couch_bridge', 'fault'),
                                                         ('couch_plant', 'estop')]


def test_a_second_reset_before_the_answer_keeps_the_first_mark() -> None:
    f = DriveReports()
    f.admit(report('estop', 2), T)
    send_reset(f)
    f.admit(report('estop', 2), T)
    f.reset_queued(T)  # queued behind the first: the mark stays at 2
    assert f.admit(report('estop', 3), T)  # after a reset: news


def test_a_restarted_drive_is_news_and_its_low_count_is_not_late() -> None:
    f = DriveReports()
    f.admit(report('running', 5), T)
    send_reset(f)
    f.reset_answered(taken=True, now_s=T)  # floor 6 for run-a
    assert not f.admit(report('estop', 5), T)
    # The drive restarted: counting from 0 again on a new run, and every report counts.
    assert f.admit(report('estop', 0, run='run-b'), T)
    send_reset(f)
    assert f.admit(report('estop', 0, run='run-c'), T)  # restarted during the reset too


def test_a_drive_without_a_count_is_followed_only_outside_a_reset() -> None:
    f = DriveReports()
    bare = DriveReport('other_drive', 'estop', None)
    assert f.admit(bare, T)
    send_reset(f)
    assert not f.admit(bare, T)
    assert f.reset_answered(taken=True, now_s=T) == []  # a bare report is not kept: nothing orders it
    assert f.admit(bare, T)


def test_a_forged_count_stops_the_following_for_the_floor_time_at_most() -> None:
    f = DriveReports()
    f.admit(report('running', 3), T)
    f.admit(report('running', 10**15), T)  # forged: the drive's run, a huge count
    send_reset(f)
    assert not f.admit(report('running', 4), T)  # the real drive after the reset: kept
    f.reset_answered(taken=True, now_s=T)
    assert not f.admit(report('estop', 4), T + FLOOR_S - 0.01)
    assert f.admit(report('estop', 4), T + FLOOR_S + 0.01)


def test_the_floor_ends_at_the_first_report_after_the_reset() -> None:
    f = DriveReports()
    f.admit(report('estop', 3), T)
    send_reset(f)
    f.reset_answered(taken=True, now_s=T)
    assert f.admit(report('running', 4), T + 0.1)
    # One drive's reports keep their order: nothing from before the reset can follow that
    # one, so a low count now is not taken as late (it is followed like any report).
    assert f.admit(report('estop', 3), T + 0.2)


def test_a_second_reset_counts_the_first_one_taken_before_its_report_came() -> None:
    # Enable (reset 1, taken), release (this node's stop) and press again (reset 2) in quick
    # succession: the drive's report of reset 1 (count 4) has not come yet when reset 2 is
    # sent. Its report of the stop carries count 4; it comes from before reset 2, and must
    # not stop the couch just pressed into motion (a loaded run's probe caught it).
    f = DriveReports()
    f.admit(report('running', 3), T)
    send_reset(f)
    f.reset_answered(taken=True, now_s=T)
    f.reset_queued(T)  # the second press, behind the stop
    assert not f.admit(report('running', 4), T)  # reset 1's report, late
    assert not f.admit(report('stopped', 4), T)  # the stop before reset 2
    f.reset_answered(taken=True, now_s=T)
    assert not f.admit(report('stopped', 4), T + 0.5)
    assert f.admit(report('estop', 5), T + 0.6)  # after reset 2: followed


def test_a_forged_count_lasts_until_the_drive_reports_again() -> None:
    # One drive's reports keep their order: a count lower than the one before follows a
    # forged one. The last count followed is the known one, so a forged huge count does
    # not become every later reset's mark (which would drop the drive's real reports for
    # the floor time after each reset, for ever).
    f = DriveReports()
    f.admit(report('running', 6), T)
    f.admit(report('running', 10**15), T)  # forged
    f.admit(report('running', 6), T + 1.0)  # the drive's next periodic report
    send_reset(f, T + 1.1)
    assert not f.admit(report('stopped', 6), T + 1.1)  # from before the reset: kept
    assert f.reset_answered(taken=True, now_s=T + 1.2) == []
    assert not f.admit(report('stopped', 6), T + 1.3)  # late
    assert f.admit(report('estop', 7), T + 1.4)  # after it, within the floor time: followed


def test_a_reset_waits_to_hear_from_the_drive_and_its_first_report_is_the_mark() -> None:
    # The first press after a start: this node has not heard from the drive (its first
    # report is still on its way through discovery). The press's reset waits; the stop's
    # report arriving meanwhile comes from before the reset and gives the mark, so that it
    # and its late copies cannot stop the couch the press released (a loaded CI run).
    f = DriveReports()
    f.reset_queued(T)
    assert not f.may_send_reset(T + HEAR_S - 0.01)
    assert not f.admit(report('stopped', 3), T + 0.3)  # before the reset: kept, the mark
    assert f.may_send_reset(T + 0.3)
    f.reset_dispatched()
    assert f.admit(report('running', 4), T + 0.35)  # the reset's own report: news
    assert f.reset_answered(taken=True, now_s=T + 0.4) == []
    assert f.admit(report('estop', 4), T + 0.5)  # the floor ended at count 4: followed


def test_late_copies_of_the_first_report_are_dropped_after_a_reset_that_waited() -> None:
    f = DriveReports()
    f.reset_queued(T)
    assert not f.admit(report('stopped', 3), T + 0.3)
    f.reset_dispatched()
    assert f.reset_answered(taken=True, now_s=T + 0.4) == []
    assert not f.admit(report('stopped', 3), T + 0.5)  # published before the reset
    assert f.admit(report('running', 4), T + 0.6)


def test_a_reset_is_sent_blind_after_the_wait_and_then_orders_nothing() -> None:
    # A drive that reports nothing (no /diagnostics, or not matched yet after HEAR_S): the
    # reset goes anyway, and a report of a drive not known when it went is followed.
    f = DriveReports()
    f.reset_queued(T)
    assert f.may_send_reset(T + HEAR_S)
    f.reset_dispatched()
    assert f.admit(report('estop', 0), T + HEAR_S + 0.1)
    assert f.reset_answered(taken=True, now_s=T + HEAR_S + 0.2) == []
    assert f.admit(report('estop', 0), T + HEAR_S + 0.3)


def test_once_heard_a_reset_goes_at_once() -> None:
    f = DriveReports()
    f.admit(DriveReport('other_drive', 'running', None), T)  # heard, even without a count
    f.reset_queued(T)
    assert f.may_send_reset(T)


def test_a_reset_queued_behind_one_on_its_way_is_marked_by_the_first_ones_count() -> None:
    # Enable, release and press within milliseconds (the probe after the first press, a
    # loaded CI run): reset 1 is on its way, the release's stop and reset 2 wait behind
    # it. The stop's report, with reset 1's count, comes after reset 1's answer; it comes
    # from before reset 2 and must not stop the couch the second press released.
    f = DriveReports()
    f.admit(report('running', 0), T)
    send_reset(f)  # reset 1
    f.reset_queued(T + 0.003)  # reset 2, behind the stop
    assert f.admit(report('running', 1), T + 0.006)  # reset 1's own report: news
    assert f.reset_answered(taken=True, now_s=T + 0.007) == []
    assert f.resetting  # reset 2 is still to come
    assert not f.admit(report('stopped', 1), T + 0.012)  # the stop, before reset 2: kept
    f.reset_dispatched()
    assert f.admit(report('running', 2), T + 0.028)  # reset 2's own report
    assert f.reset_answered(taken=True, now_s=T + 0.029) == []
    assert not f.resetting
    assert not f.admit(report('stopped', 1), T + 0.5)  # a late copy
    assert f.admit(report('estop', 2), T + 0.6)  # after reset 2: followed


def test_a_refused_reset_with_another_behind_it_gives_back_its_kept_report() -> None:
    f = DriveReports()
    f.admit(report('running', 0), T)
    send_reset(f)
    f.reset_queued(T)
    kept = report('estop', 0)  # e-stopped before reset 1, which the drive refuses
    assert not f.admit(kept, T)
    assert f.reset_answered(taken=False, now_s=T) == [kept]
    assert f.resetting
    assert f.admit(report('estop', 1), T)  # a reset taken since (another client's): news


def test_resets_dropped_from_the_queue_leave_the_one_on_its_way() -> None:
    f = DriveReports()
    f.admit(report('running', 0), T)
    send_reset(f)
    f.reset_queued(T)
    f.reset_queued(T)
    assert not f.admit(report('stopped', 0), T)  # kept for reset 1
    assert f.reset_dropped(T) == [] and f.reset_dropped(T) == []  # an e-stop drops two
    assert f.resetting  # reset 1 is still on its way
    assert f.reset_answered(taken=True, now_s=T) == []
    assert not f.resetting
    assert not f.admit(report('stopped', 0), T + 0.1)  # late: from before reset 1
    f.reset_queued(T + 1.0)
    kept = report('estop', 1)
    assert not f.admit(kept, T + 1.1)
    assert f.reset_dropped(T + 1.2) == [kept]  # the only one: nothing reset, the report holds
    assert not f.resetting
