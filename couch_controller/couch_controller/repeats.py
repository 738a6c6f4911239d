"""Which rejections of a correction request the controller reports, when one request comes
again and again.

An imaging system that sends one request at 200 Hz (a broken one, or the adversarial
probe) is refused 200 times a second for the same reason. Reporting each on
``/couch/correction_status`` (whose history keeps the last 10) pushes the one status that
matters, the correction's result, out of the history of any subscriber that is a little
behind, and writes 200 log lines a second. So the first rejection of one request (its
stamp) for one reason (its wording, numbers aside: a growing age is one reason) is
reported at once; repeats within :data:`REPEAT_S` are counted, and the next one after it
is reported with that count. Rejections of distinct requests are each reported: each
request is owed its answer.

Pure logic: no ROS, no clock.
"""

from __future__ import annotations

import re
from collections import OrderedDict

#: At most one report a second of one rejection of one request, s.
REPEAT_S = 1.0
#: How many (request, reason) pairs are remembered (the oldest is forgotten first).
REMEMBERED = 256

_NUMBER = re.compile(r'[-+]?[0-9][0-9.e+-]*')


class RepeatedRejections:
    """See the module's text."""

    def __init__(self, repeat_s: float = REPEAT_S, remembered: int = REMEMBERED) -> None:
        self.repeat_s, self.remembered = repeat_s, remembered
        # (stamp, reason's shape) -> (last reported at, repeats held back since)
        self._seen: OrderedDict[tuple[int | None, str], tuple[float, int]] = OrderedDict()

    def report(self, stamp_ns: int | None, reason: str, now_s: float) -> int | None:
        """None when this rejection is held back (counted); otherwise how many like it were
        held back since the last report of it (0 the first time)."""
        key = (stamp_ns, _NUMBER.sub('#', reason))
        seen = self._seen.get(key)
        if seen is not None and now_s - seen[0] < self.repeat_s:
            self._seen[key] = (seen[0], seen[1] + 1)
            return None
        held = 0 if seen is None else seen[1]
        self._seen[key] = (now_s, 0)
        self._seen.move_to_end(key)
        while len(self._seen) > self.remembered:
            self._seen.popitem(last=False)
        return held
