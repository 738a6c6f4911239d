"""Machine-wide claims on ROS domain ids, so that concurrent runs never see each other.

Plain Python (no rclpy). A claim is an exclusive ``flock`` on one lock file per domain id in
a folder of the temporary directory, held until the claiming process exits or releases it:
the test suite (one claim per pytest process) and ``couch_demo`` use the same folder, so a
demo and a test run on one machine never share a domain. Processes that do not use this
module are not seen by the lock: ``couch_demo`` also asks DDS whether anybody else is on a
domain before it keeps it (see ``couch_interfaces.node_support.domain_is_quiet``).
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

from couch_interfaces.errors import ContractError

#: Domain ids that are safe for Fast DDS's default ports on every platform (ROS 2 docs: 0–101;
#: above 232 the port numbers overflow). 0 is everybody's default, so it is never claimed.
FIRST_DOMAIN_ID = 1
LAST_DOMAIN_ID = 100

LOCK_DIR = Path(tempfile.gettempdir()) / 'couch-ros-domain-locks'


class DomainClaim:
    """A held claim on one domain id; :meth:`release` (or process exit) gives it back."""

    def __init__(self, domain_id: int, fd: int) -> None:
        self.domain_id = domain_id
        self._fd: int | None = fd

    def release(self) -> None:
        """Give the id back (idempotent)."""
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None


def claim_domain_id(
    accept: Callable[[int], bool] | None = None,
    start: int | None = None,
    lock_dir: Path = LOCK_DIR,
) -> DomainClaim:
    """Claim a domain id in ``FIRST_DOMAIN_ID``–``LAST_DOMAIN_ID`` that nobody else holds.

    Args:
        accept: optional check of a locked candidate (for example: no other DDS participant
            answers on it); a refused candidate is released and the next one is tried.
        start: the id to try first (default: spread by pid, so concurrent claimants rarely
            race for the same lock).
        lock_dir: folder of the lock files.

    Returns:
        The claim; keep it for as long as the domain is in use.

    Raises:
        ContractError: every id is held or refused.
    """
    lock_dir.mkdir(parents=True, exist_ok=True)
    count = LAST_DOMAIN_ID - FIRST_DOMAIN_ID + 1
    first = (os.getpid() if start is None else start - FIRST_DOMAIN_ID) % count
    for offset in range(count):
        domain_id = FIRST_DOMAIN_ID + (first + offset) % count
        fd = os.open(lock_dir / f'{domain_id}.lock', os.O_CREAT | os.O_RDWR, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            continue
        claim = DomainClaim(domain_id, fd)
        if accept is None or accept(domain_id):
            return claim
        claim.release()
    msg = (f'no free ROS domain id in {FIRST_DOMAIN_ID}-{LAST_DOMAIN_ID}: all are held by '
           f'other runs (lock files in {lock_dir}) or in use; set ROS_DOMAIN_ID to choose one')
    raise ContractError(msg)
