"""Errors of couch_bridge: one root, :class:`BridgeError`, and every one a ``ValueError``.

A caller that sends or receives protocol bytes can refuse anything the protocol cannot carry
with one ``except ProtocolError`` and still report the specific reason; ``except
BridgeError`` catches whatever the package raises.
"""

from couch_interfaces.quoting import bounded_args


class BridgeError(Exception):
    """The root of every error couch_bridge raises; its message is bounded
    (``couch_interfaces.quoting``)."""

    def __init__(self, *args: object) -> None:
        super().__init__(*bounded_args(args))


class ProtocolError(BridgeError, ValueError):
    """A value or byte string that the couch serial protocol cannot carry."""


class FrameError(ProtocolError):
    """A frame that cannot be built (type, sequence number or payload size out of range)."""


class EncodeError(ProtocolError):
    """A value that does not fit its field of a payload (the message names the field, the
    value and the allowed range)."""


class PayloadError(ProtocolError):
    """A payload that does not decode."""


class SettingError(BridgeError, ValueError):
    """A setting of the link or the driver out of its range (a timeout, a retry count; the
    message names the setting, the value and the allowed range)."""
