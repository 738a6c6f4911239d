"""An e-stop latch with a hold before a reset, as a released-button check would have it.

Pure code, no clock: every time is an argument (s, on any monotonic clock the caller keeps).
An e-stop latches; a reset clears the latch only once the last e-stop is at least ``hold_s``
old, so that a reset sent on the heels of an e-stop (a bouncing contact, a stuck button, a
script) is refused with the reason instead of releasing the brakes.
"""

from __future__ import annotations

import math

from couch_interfaces.errors import ContractError, NonFiniteError

#: Default hold, s: how long the e-stop must be released before a reset is accepted.
DEFAULT_HOLD_S = 1.0


def _finite(value: float, what: str) -> float:
    number = float(value)
    if not math.isfinite(number):
        msg = f'{what} is {number!r} s; a finite time is required'
        raise NonFiniteError(msg)
    return number


class EstopLatch:
    """Latched by :meth:`estop`; released by a :meth:`reset` at least ``hold_s`` later.

    Args:
        hold_s: the least time between the last e-stop and an accepted reset, s (>= 0).

    Raises:
        NonFiniteError: ``hold_s`` NaN or infinite.
        ContractError: ``hold_s`` negative.
    """

    def __init__(self, hold_s: float = DEFAULT_HOLD_S) -> None:
        hold = _finite(hold_s, 'e-stop reset hold')
        if hold < 0.0:
            msg = f'e-stop reset hold is {hold!r} s; it must be >= 0'
            raise ContractError(msg)
        self.hold_s = hold
        self._estop_s: float | None = None
        self._latched = False

    @property
    def latched(self) -> bool:
        """Whether an e-stop holds that no accepted reset has released."""
        return self._latched

    @property
    def estop_s(self) -> float | None:
        """The time of the last e-stop (None before the first)."""
        return self._estop_s

    def estop(self, now_s: float) -> None:
        """An e-stop at ``now_s``: latch, and restart the hold (a later e-stop counts).

        Raises:
            NonFiniteError: ``now_s`` NaN or infinite.
        """
        now = _finite(now_s, 'e-stop time')
        self._estop_s = now if self._estop_s is None else max(self._estop_s, now)
        self._latched = True

    def reset(self, now_s: float) -> tuple[bool, str]:
        """A reset at ``now_s``: (accepted, reason). Refused while the last e-stop is younger
        than ``hold_s`` (also when ``now_s`` lies before it); the latch then stays.

        Raises:
            NonFiniteError: ``now_s`` NaN or infinite.
        """
        now = _finite(now_s, 'reset time')
        if not self._latched or self._estop_s is None:
            return True, 'no e-stop latched'
        since_s = now - self._estop_s
        if since_s < self.hold_s:
            # Rounded down, so that a refusal never reads as if the hold had passed.
            ago = math.floor(since_s * 10.0) / 10.0
            return False, (f'e-stop {ago:.1f} s ago: a reset needs the e-stop released for '
                           f'at least {self.hold_s:g} s')
        self._latched = False
        return True, f'e-stop released {since_s:.1f} s ago: reset'
