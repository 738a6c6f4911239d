"""Which drive reports the controller follows around its own resets (pure logic)."""

from __future__ import annotations

import pytest

from couch_controller.drive_reports import FLOOR_S, DriveReport, DriveReports
from couch_interfaces.drive_resets import ResetCount
from couch_interfaces.errors import ContractError

T = 100.0  # s, any clock


def report(state: str, count: int, run: str = 'run-a', drive: str = 'couch_plant') -> DriveReport:
    return DriveReport(drive, state, ResetCount(run, count))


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
    f.reset_sent()
    # The drive's e-stop report, published before it took the reset, comes during the reset
    # and after its answer: neither may stop the couch the operator released.
    assert not f.admit(report('estop', 3), T)
    assert f.reset_answered(taken=True, now_s=T) == []
    assert not f.admit(report('estop', 3), T)
    assert f.admit(report('running', 4), T)


def test_an_estop_after_the_reset_is_followed_at_once_even_before_the_answer() -> None:
    f = DriveReports()
    f.admit(report('running', 3), T)
    f.reset_sent()
    # The drive took the reset (count 4), then its button was pressed: the report beats the
    # answer. It is news, followed now, not a second later.
    assert f.admit(report('estop', 4), T)
    assert f.reset_answered(taken=True, now_s=T) == []
    assert f.admit(report('estop', 4), T)


def test_a_refused_reset_gives_back_the_report_kept_meanwhile() -> None:
    f = DriveReports()
    f.admit(report('running', 3), T)
    f.reset_sent()
    kept = report('estop', 3)  # e-stopped before the reset, which the drive then refused
    assert not f.admit(kept, T)
    assert f.reset_answered(taken=False, now_s=T) == [kept]
    assert f.admit(report('estop', 3), T)  # nothing was reset: the count still says now
    assert f.reset_answered(taken=True, now_s=T) == []  # an answer with no reset sent: nothing


def test_only_the_latest_kept_report_per_drive_comes_back() -> None:
    f = DriveReports()
    f.admit(report('running', 1), T)
    f.admit(report('running', 8, drive='couch_bridge'), T)
    f.reset_sent()
    f.admit(report('stopped', 1), T)
    f.admit(report('estop', 1), T)
    f.admit(report('fault', 8, drive='couch_bridge'), T)
    back = f.reset_answered(taken=False, now_s=T)
    assert sorted((r.drive, r.state) for r in back) == [('couch_bridge', 'fault'),
                                                         ('couch_plant', 'estop')]


def test_a_second_reset_before_the_answer_keeps_the_first_mark() -> None:
    f = DriveReports()
    f.admit(report('estop', 2), T)
    f.reset_sent()
    f.admit(report('estop', 2), T)
    f.reset_sent()  # queued behind the first: the mark stays at 2
    assert f.admit(report('estop', 3), T)  # after a reset: news


def test_a_restarted_drive_is_news_and_its_low_count_is_not_late() -> None:
    f = DriveReports()
    f.admit(report('running', 5), T)
    f.reset_sent()
    f.reset_answered(taken=True, now_s=T)  # floor 6 for run-a
    assert not f.admit(report('estop', 5), T)
    # The drive restarted: counting from 0 again on a new run, and every report counts.
    assert f.admit(report('estop', 0, run='run-b'), T)
    f.reset_sent()
    assert f.admit(report('estop', 0, run='run-c'), T)  # restarted during the reset too


def test_a_drive_without_a_count_is_followed_only_outside_a_reset() -> None:
    f = DriveReports()
    bare = DriveReport('other_drive', 'estop', None)
    assert f.admit(bare, T)
    f.reset_sent()
    assert not f.admit(bare, T)
    assert f.reset_answered(taken=True, now_s=T) == []  # a bare report is not kept: nothing orders it
    assert f.admit(bare, T)


def test_a_forged_count_stops_the_following_for_the_floor_time_at_most() -> None:
    f = DriveReports()
    f.admit(report('running', 3), T)
    f.admit(report('running', 10**15), T)  # forged: the drive's run, a huge count
    f.reset_sent()
    assert not f.admit(report('running', 4), T)  # the real drive after the reset: kept
    f.reset_answered(taken=True, now_s=T)
    assert not f.admit(report('estop', 4), T + FLOOR_S - 0.01)
    assert f.admit(report('estop', 4), T + FLOOR_S + 0.01)


def test_the_floor_ends_at_the_first_report_after_the_reset() -> None:
    f = DriveReports()
    f.admit(report('estop', 3), T)
    f.reset_sent()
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
    f.reset_sent()
    f.reset_answered(taken=True, now_s=T)
    f.reset_sent()  # the second press, behind the stop
    assert not f.admit(report('running', 4), T)  # reset 1's report, late
    assert not f.admit(report('stopped', 4), T)  # the stop before reset 2
    f.reset_answered(taken=True, now_s=T)
    assert not f.admit(report('stopped', 4), T + 0.5)
    assert f.admit(report('estop', 5), T + 0.6)  # after reset 2: followed


def test_a_late_report_does_not_lower_the_known_count() -> None:
    f = DriveReports()
    f.admit(report('running', 6), T)
    f.admit(report('running', 5), T)  # late, or forged: the drive took 6 resets already
    f.reset_sent()
    assert not f.admit(report('stopped', 6), T)  # from before the reset: kept
