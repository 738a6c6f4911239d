"""Which of a drive's state reports the controller may act on, around its own resets.

A drive (the plant node, the serial bridge) reports its state on ``/diagnostics`` and
answers the controller's ``/couch/drive/reset`` on a service: two channels, and either can
arrive first. A report published before the drive took the reset says ``estop`` or
``stopped`` about a drive that is running again, and following it would stop the couch the
operator just released. A report published after the reset says what the drive did since
(a button on the couch, a direct call), and must be followed at once: ignoring it until the
next periodic report (1 s) leaves the controller idle beside an e-stopped drive.

Stamps cannot order the two: the answer has none, and the drive's clock is not this node's.
So every report carries the drive's reset count (``drive_resets``,
:class:`~couch_interfaces.drive_resets.ResetCount`: the resets it has taken since it
started, and which run of the drive that is). While this node's reset is on its way, a
report whose count is above the one known when the reset was queued (the mark) comes from
after some reset, and is followed; one at or below it is kept. When the reset is answered, the kept
report is dropped if the reset was taken (it described the drive before it) and followed if
it was refused (nothing changed). Later reports at or below that count are late ones from
before the reset, and are dropped, until the first report at or above it (one drive's reports
keep their order, so none from before can follow it) or for :data:`FLOOR_S` at most (the
count comes from the graph, which anyone can publish on: a forged count stops the
following for that long, no longer).

Resets can queue behind each other (enable, release and press again within a few
milliseconds: the first reset is on its way, the release's stop and the second reset wait
behind it). The stop's report then comes after the first reset's answer, with the count of
the first reset, and must not be followed: the mark of the second reset is the count the
first one left, and the second reset is on its way until its own answer.

A report after a reset that was not this node's (another client's, taken just before) is
followed too: at worst it e-stops the controller beside a drive that the reset released,
and the controller then e-stops the drive again. The e-stop wins.

The mark needs a count: a reset sent before this node has heard from the drive at all (the
first press after a start, before the drive's first report came through discovery) has
none, and the drive's report of the stop before it would be taken for news (a loaded CI
run caught that). So a reset waits in the queue until the drive has reported once, for
:data:`HEAR_S` at most (:meth:`DriveReports.may_send_reset`); a report arriving while it
waits is from before it, and gives the mark. A reset sent blind after that wait (a drive
that reports nothing) orders nothing.

The count known per drive is the one of its last report followed, not the highest ever
seen: one drive's reports keep their order, so a count lower than the one before can only
follow a forged one (or be forged itself). A forged huge count that stayed the known one
would hold every later reset's mark above the drive's real count, and drop the drive's
real reports for :data:`FLOOR_S` after each; as the last one, it lasts until the drive's
next report, a second at most.

Pure logic: no ROS, no clock.
"""

from __future__ import annotations

from dataclasses import dataclass

from couch_interfaces.drive_resets import ResetCount

#: How long after a reset's answer reports from before it are still dropped, s: a drive
#: reports every second, so a report from before the reset comes well within this.
FLOOR_S = 2.0

#: How long a reset waits to hear from a drive that has not reported yet, s: a drive
#: reports every second.
HEAR_S = 1.5


@dataclass(frozen=True)
class DriveReport:
    """One drive state report: the drive's name, its state, its reset count (``None`` for a
    drive that does not report one)."""

    drive: str
    state: str
    resets: ResetCount | None


class DriveReports:
    """Decides which reports to act on; see the module's text for the rule."""

    def __init__(self) -> None:
        # The count known per drive: that of its last report followed, or implied by a
        # reset of this node's that the drive took (its report may not have come yet).
        self.latest: dict[str, ResetCount] = {}
        self.heard = False  # from any drive, with a count or without
        # Reports below it come from before a reset: the count, and until when (s).
        self.floor: dict[str, tuple[ResetCount, float]] = {}
        self.outstanding = 0  # this node's resets queued or on their way, not answered
        self.sent: dict[str, ResetCount] = {}  # the mark: the counts known before the next
        self.queued_s = 0.0  # when the first outstanding reset was queued
        self.dispatched = False  # whether the next reset to be answered left the queue
        self.kept: dict[str, DriveReport] = {}  # reports held while a reset is on its way

    @property
    def resetting(self) -> bool:
        return self.outstanding > 0

    def reset_queued(self, now_s: float) -> None:
        """This node queued a reset at ``now_s``. One queued behind another (a release and
        a press while the first is on its way) keeps the mark: it moves on to the first
        one's count when that one is answered."""
        if self.outstanding == 0:
            self.sent = dict(self.latest)
            self.queued_s = now_s
            self.dispatched = False
            self.kept.clear()
        self.outstanding += 1

    def may_send_reset(self, now_s: float) -> bool:
        """Whether the queued reset may go to the drive at ``now_s``: once a drive has
        reported (so that its count is the mark), or after :data:`HEAR_S` without."""
        return self.heard or now_s - self.queued_s >= HEAR_S

    def reset_dispatched(self) -> None:
        """A queued reset went to the drive: reports of a drive unknown until now can no
        longer be placed before it."""
        self.dispatched = True

    def reset_answered(self, taken: bool, now_s: float) -> list[DriveReport]:
        """The reset answered first was answered at ``now_s`` (any clock, the one
        :meth:`admit` gets), or given up on, or dropped from the queue: ``taken`` if the
        drive took it. Returns the kept reports to act on now (those of a reset that was
        refused or not answered)."""
        if self.outstanding == 0:
            return []
        self.outstanding -= 1
        kept, self.kept = list(self.kept.values()), {}
        if taken:
            kept = []
            for drive, count in self.sent.items():
                floor = count.taken()
                self.floor[drive] = (floor, now_s + FLOOR_S)
                known = self.latest.get(drive)
                if known is None or known.run != floor.run or known.count < floor.count:
                    self.latest[drive] = floor
        # The next one queued behind it, if any, is marked by the counts as they are now.
        self.sent = dict(self.latest)
        self.dispatched = False
        return kept

    def reset_dropped(self, now_s: float) -> list[DriveReport]:
        """The reset queued last was dropped before it left the queue (an e-stop drops the
        queue). Returns the kept reports to act on now, if no other reset is outstanding."""
        if self.outstanding > 1:
            self.outstanding -= 1
            return []
        return self.reset_answered(taken=False, now_s=now_s)

    def admit(self, report: DriveReport, now_s: float) -> bool:
        """Whether to act on ``report``, arrived at ``now_s``, now (a report held back may
        come back from :meth:`reset_answered`)."""
        self.heard = True
        count, drive = report.resets, report.drive
        if count is None:
            # A drive without a count: nothing orders its reports against the reset, so
            # none is acted on while the reset is on its way (the next one after is).
            return not self.resetting
        floor, until_s = self.floor.get(drive, (None, 0.0))
        if floor is not None:
            if now_s <= until_s and floor.run == count.run and count.count < floor.count:
                return False  # late: published before a reset of this node's was taken
            del self.floor[drive]
        if self.resetting:
            mark = self.sent.get(drive)
            if mark is None and not self.dispatched:
                mark = self.sent[drive] = count  # the reset waited for this: from before it
            if mark is None or count.run != mark.run or count.count > mark.count:
                self.latest[drive] = count
                return True  # after a reset (or a drive that restarted): news
            self.kept[drive] = report
            return False
        self.latest[drive] = count
        return True
