"""Errors of the robot side: one root, translated at the CLI into the design's exit codes."""

from __future__ import annotations


class EpuckError(Exception):
    """Root of every error raised by firmware_protocol."""


class ProtocolError(EpuckError, ValueError):
    """Bytes that are not a valid e-puck reply (malformed, truncated, wrong letter)."""

    def __init__(self, message: str, data: bytes = b"") -> None:
        super().__init__(f"{message}: {data!r}" if data else message)
        self.data = data


class LinkError(EpuckError):
    """The link to the robot failed."""


class LinkTimeoutError(LinkError, TimeoutError):
    """A transaction got no valid reply within its deadline and retries."""


class PortError(LinkError):
    """The port cannot be opened (missing, permission denied, busy)."""


class NotAnEpuckError(PortError):
    """The device on the port does not answer like an e-puck."""


class LinkLostError(LinkError):
    """The robot stayed unreachable for the whole reconnect budget."""
