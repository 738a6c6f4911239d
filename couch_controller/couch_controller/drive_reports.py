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
report whose count is above the one last seen when the reset was sent comes from after some
reset, and is followed; one at or below it is kept. When the reset is answered, the kept
report is dropped if the reset was taken (it described the drive before it) and followed if
it was refused (nothing changed). Later reports at or below that count are late ones from
before the reset, and are dropped, until the first report above it (one drive's reports
keep their order, so none from before can follow it) or for :data:`FLOOR_S` at most (the
count comes from the graph, which anyone can publish on: a forged count stops the
following for that long, no longer).

A report after a reset that was not this node's (another client's, taken just before) is
followed too: at worst it e-stops the controller beside a drive that the reset released,
and the controller then e-stops the drive again. The e-stop wins.

Pure logic: no ROS, no clock.
"""

from __future__ import annotations

from dataclasses import dataclass

from couch_interfaces.drive_resets import ResetCount

#: How long after a reset's answer reports from before it are still dropped, s: a drive
#: reports every second, so a report from before the reset comes well within this.
FLOOR_S = 2.0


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
        # The highest count known per drive: seen in a report, or implied by a reset of this
        # node's that the drive took (its report may not have come yet).
        self.latest: dict[str, ResetCount] = {}
        # Reports below it come from before a reset: the count, and until when (s).
        self.floor: dict[str, tuple[ResetCount, float]] = {}
        self.sent: dict[str, ResetCount] | None = None  # the counts when the reset was sent
        self.kept: dict[str, DriveReport] = {}  # reports held while the reset is on its way

    @property
    def resetting(self) -> bool:
        return self.sent is not None

    def reset_sent(self) -> None:
        """This node sent (or queued) a reset; a second one before its answer changes
        nothing (the counts seen before the first stay the mark)."""
        if self.sent is None:
            self.sent = dict(self.latest)
            self.kept.clear()

    def reset_answered(self, taken: bool, now_s: float) -> list[DriveReport]:
        """The reset was answered at ``now_s`` (any clock, the one :meth:`admit` gets):
        ``taken`` if the drive took it. Returns the kept reports to act on now (those of a
        reset that was refused or not answered)."""
        sent, self.sent = self.sent, None
        kept, self.kept = list(self.kept.values()), {}
        if sent is None:
            return []
        if not taken:
            return kept
        for drive, count in sent.items():
            floor = count.taken()
            self.floor[drive] = (floor, now_s + FLOOR_S)
            self._know(drive, floor)
        return []

    def _know(self, drive: str, count: ResetCount) -> None:
        known = self.latest.get(drive)
        if known is None or known.run != count.run or known.count < count.count:
            self.latest[drive] = count

    def admit(self, report: DriveReport, now_s: float) -> bool:
        """Whether to act on ``report``, arrived at ``now_s``, now (a report held back may
        come back from :meth:`reset_answered`)."""
        count = report.resets
        if count is None:
            # A drive without a count: nothing orders its reports against the reset, so
            # none is acted on while the reset is on its way (the next one after is).
            return not self.resetting
        self._know(report.drive, count)
        if self.sent is not None:
            mark = self.sent.get(report.drive)
            if mark is None or count.run != mark.run or count.count > mark.count:
                return True  # after a reset (or a drive that restarted): news
            self.kept[report.drive] = report
            return False
        floor, until_s = self.floor.get(report.drive, (None, 0.0))
        if floor is not None:
            if now_s <= until_s and floor.run == count.run and count.count < floor.count:
                return False  # late: published before this node's reset was taken
            del self.floor[report.drive]
        return True
