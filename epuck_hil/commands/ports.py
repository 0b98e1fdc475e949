"""``epuck-hil ports [--json] [--all]``: the serial ports that may be an e-puck, and why."""

from __future__ import annotations

import argparse
import json
from typing import Any

from epuck_hil import exitcodes


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``ports`` sub-command."""
    parser = subparsers.add_parser(
        "ports",
        help="list serial ports that may be an e-puck (rfcomm, e-puck2 USB), with why",
        description="List the serial ports that may be an e-puck: Bluetooth RFCOMM devices "
        "(/dev/rfcomm*: e-puck1 channel 1, e-puck2 channel 2) and the e-puck2's USB port whose "
        "product string is 'e-puck2 STM32F407' (selector 8). The e-puck2 programmer's ports "
        "(GDB server, serial monitor) are listed as not this one. Pass the device as --port.",
    )
    parser.add_argument("--json", action="store_true", help="print a JSON list")
    parser.add_argument("--all", action="store_true",
                        help="also list ports where nothing says e-puck")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Print the ports."""
    from epuck_hil.ports import UNLIKELY, list_ports

    reports = [r for r in list_ports() if args.all or r.verdict != UNLIKELY]
    if args.json:
        print(json.dumps([r.to_dict() for r in reports], indent=2))
        return exitcodes.OK
    if not reports:
        print("no serial port looks like an e-puck (pair it and `rfcomm bind`, or plug the "
              "e-puck2 in by USB with the selector on 8); --all lists every port")
        return exitcodes.OK
    width = max(len(r.device) for r in reports)
    for r in reports:
        extra = f"  [{r.product or r.description}]" if (r.product or r.description) else ""
        print(f"{r.device:<{width}}  {r.verdict:<12}  {r.reason}{extra}")
    return exitcodes.OK
