"""Input echoed back is bounded: what a refusal or a log line quotes of what it refuses.

A correction request whose frame id is 1 MB was refused with a status that carried the 2 MB
of text back (its ``repr`` in the reason, the reason in the message and in a value), and the
log line with it; on this 2-core machine the room's 1 kHz loops lost steps meanwhile. A
reason needs to say *what* was wrong, not to repeat the input: :func:`quote` cuts any text to
:data:`MAX_QUOTE` characters and says how much it left out, :func:`quoted` does the same for
a value shown with ``repr``, and the errors of every deployable package (``ContractError``,
``ControllerError``, ``BridgeError``) and every status built with
``couch_interfaces.conversions.status_to_msg`` are bounded by them, whatever their origin.

Pure: no rclpy, no clock.
"""

from __future__ import annotations

#: What a refusal quotes of an input at most, characters.
MAX_QUOTE = 300
#: What an error message, a status message or a status value carries at most, characters.
MAX_TEXT = 2000


def quote(text: str, limit: int = MAX_QUOTE) -> str:
    """``text`` cut to ``limit`` characters, saying how many were left out."""
    if len(text) <= limit:
        return text
    return f'{text[:limit]}… ({len(text) - limit} more characters)'


def quoted(value: object, limit: int = MAX_QUOTE // 3) -> str:
    """``repr(value)``, a string cut to ``limit`` characters first (so that a huge input
    is never copied whole into a message)."""
    if isinstance(value, str) and len(value) > limit:
        return f'{value[:limit]!r}… ({len(value) - limit} more characters)'
    return quote(repr(value), limit)


def bounded_args(args: tuple[object, ...]) -> tuple[object, ...]:
    """An exception's arguments with every string cut to :data:`MAX_TEXT` characters."""
    return tuple(quote(a, MAX_TEXT) if isinstance(a, str) else a for a in args)
