"""Stand-in for ``firmware_protocol.send_emergency_stop`` (same signature, same bytes rule).

LEAD: replace every import of this module with ``from firmware_protocol import
send_emergency_stop`` once the link branch's padded stop is on main, then delete this file.
"""

from __future__ import annotations

import contextlib
import time

PADDING_BYTES = 8
"""Zero bytes that complete any binary command of either dialect cut short on the wire."""


def send_emergency_stop(port_url: str, dialect: str | None, *, repeat: int = 3) -> None:
    """Open ``port_url``, write zero padding + ``\\rS\\r`` ``repeat`` times (no replies awaited),
    close it; raises the port's ``OSError``/``SerialException`` when it cannot be opened."""
    from firmware_protocol.link import open_serial_port

    del dialect  # the stand-in pads for the longest command of both dialects
    port = open_serial_port(port_url, 0.05)
    try:
        for _ in range(max(1, repeat)):
            port.write(b"\x00" * PADDING_BYTES + b"\rS\r")
        flush = getattr(port, "flush", None)
        if callable(flush):
            with contextlib.suppress(Exception):
                flush()
        time.sleep(0.05)  # let the bytes leave before closing
    finally:
        with contextlib.suppress(Exception):
            port.close()
