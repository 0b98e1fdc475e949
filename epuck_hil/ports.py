"""Find the serial ports that may be an e-puck, and say why (``epuck-hil ports``).

Sources: ``serial.tools.list_ports.comports()`` plus ``/dev/rfcomm*`` (a bound Bluetooth RFCOMM
device is not always listed). What identifies an e-puck:

* ``/dev/rfcommN``: Bluetooth RFCOMM; the e-puck1 serves the SerCom protocol on channel 1, the
  e-puck2 on channel 2 (``rfcomm bind N ADDRESS 1|2``).
* USB product string ``e-puck2 STM32F407``: the e-puck2's main processor over USB (selector 8).
* ``e-puck2 GDB Server`` / ``e-puck2 Serial Monitor``: the e-puck2's on-board programmer: a USB
  port of the robot, but not the one that speaks the protocol.
* A port whose name says ``e-puck`` (macOS and Windows name paired Bluetooth ports after the robot).
"""

from __future__ import annotations

import glob
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from typing import Any

CANDIDATE = "candidate"
"""The port may be an e-puck that speaks the protocol."""
NOT_THIS_ONE = "not-this-one"
"""A port of an e-puck2 that is not the protocol port (the programmer's)."""
UNLIKELY = "unlikely"
"""Nothing says e-puck."""

RFCOMM_REASON = "Bluetooth RFCOMM (e-puck1 channel 1 / e-puck2 channel 2)"
USB_MAIN_REASON = "e-puck2 main processor over USB (selector 8)"
_PROGRAMMER = {
    "e-puck2 gdb server": "e-puck2 programmer's GDB server: not this one "
                          "(use the port whose product is 'e-puck2 STM32F407')",
    "e-puck2 serial monitor": "e-puck2 programmer's serial monitor: not this one "
                              "(use the port whose product is 'e-puck2 STM32F407')",
}


@dataclass(frozen=True)
class PortReport:
    """One serial port and the verdict on it."""

    device: str
    verdict: str
    reason: str
    description: str | None = None
    product: str | None = None
    interface: str | None = None
    manufacturer: str | None = None
    vid: int | None = None
    pid: int | None = None
    serial_number: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return asdict(self)


def _text(value: Any) -> str | None:
    if value is None:
        return None
    text = str(value).strip()
    return None if not text or text == "n/a" else text


def classify(info: Any) -> PortReport:
    """The verdict on one port info (anything with pyserial's ``ListPortInfo`` attributes)."""
    device = str(info.device)
    fields = {name: _text(getattr(info, name, None))
              for name in ("description", "product", "interface", "manufacturer",
                           "serial_number")}
    vid, pid = getattr(info, "vid", None), getattr(info, "pid", None)
    strings = " | ".join(v for v in (fields["product"], fields["interface"],
                                     fields["description"]) if v).lower()

    def report(verdict: str, reason: str) -> PortReport:
        return PortReport(device, verdict, reason, vid=vid, pid=pid, **fields)

    for needle, reason in _PROGRAMMER.items():
        if needle in strings:
            return report(NOT_THIS_ONE, reason)
    if "e-puck2 stm32f407" in strings:
        return report(CANDIDATE, USB_MAIN_REASON)
    name = device.rsplit("/", 1)[-1]
    if name.startswith("rfcomm"):
        return report(CANDIDATE, RFCOMM_REASON)
    if "e-puck" in name.lower() or "epuck" in name.lower() or "e-puck" in strings:
        return report(CANDIDATE, "serial port named after an e-puck (a paired Bluetooth port)")
    return report(UNLIKELY, "nothing identifies an e-puck")


@dataclass(frozen=True)
class _RfcommInfo:
    device: str
    description: str = "Bluetooth RFCOMM device"


def _system_ports() -> list[Any]:
    from serial.tools import list_ports

    return list(list_ports.comports())


def list_ports(
    infos: Iterable[Any] | None = None,
    rfcomm: Callable[[], Iterable[str]] = lambda: sorted(glob.glob("/dev/rfcomm*")),
) -> list[PortReport]:
    """Every serial port with its verdict, candidates first (then not-this-one, then the rest).

    ``infos`` replaces ``comports()`` and ``rfcomm`` the ``/dev/rfcomm*`` glob (tests).
    """
    ports = list(_system_ports() if infos is None else infos)
    seen = {str(p.device) for p in ports}
    ports += [_RfcommInfo(device) for device in rfcomm() if device not in seen]
    order = {CANDIDATE: 0, NOT_THIS_ONE: 1, UNLIKELY: 2}
    reports = [classify(p) for p in ports]
    return sorted(reports, key=lambda r: (order[r.verdict], r.device))
