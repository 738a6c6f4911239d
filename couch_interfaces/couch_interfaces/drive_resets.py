"""A drive's reset count, as it reports it under :data:`~couch_interfaces.names.DRIVE_RESETS_KEY`.

The count orders the drive's state reports against its answers to resets, which travel on
different channels (see ``couch_controller.drive_reports``). The run names one start of the
drive, so that a restarted drive, counting from 0 again, is not taken for the old one.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass

from couch_interfaces.errors import ContractError
from couch_interfaces.names import DRIVE_RESETS_KEY


@dataclass(frozen=True)
class ResetCount:
    """Which run of the drive (any text without meaning), and the resets it took."""

    run: str
    count: int

    @classmethod
    def start(cls) -> ResetCount:
        """A new run of a drive, no reset taken."""
        return cls(uuid.uuid4().hex[:12], 0)

    def taken(self) -> ResetCount:
        """The count after one more reset."""
        return ResetCount(self.run, self.count + 1)

    @classmethod
    def parse(cls, value: str) -> ResetCount:
        """Read ``'<run>:<count>'``.

        Raises:
            ContractError: for anything else (no colon, an empty run, a count that is not a
                non-negative integer).
        """
        run, sep, count = value.rpartition(':')
        if not sep or not run or not count.isascii() or not count.isdigit() or len(count) > 18:
            raise ContractError(f'{DRIVE_RESETS_KEY} {value[:40]!r} is not <run>:<count>')
        return cls(run, int(count))

    def __str__(self) -> str:
        return f'{self.run}:{self.count}'
